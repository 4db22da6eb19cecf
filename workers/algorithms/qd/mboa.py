"""M-BOA, the map-based Bayesian optimisation of Intelligent Trial and Error (Cully et al., Nature 2015).

Place in the loop: the ``ite`` learner strategy loads a behaviour map (its artifact holds the
:class:`~workers.algorithms.qd.archive.Archive`) and builds :class:`MBOA` from the elites' descriptors and
performances. Each learn job asks :meth:`MBOA.next` for a niche, runs that niche's gait on the damaged
robot, feeds the measured performance back with :meth:`MBOA.observe`, and ends the adaptation when
:meth:`MBOA.should_stop` says so. :meth:`MBOA.posterior` gives the heat maps of ``gplab report``.

The model: ``P(x) ~ GP(m(x), k(x, x'))`` over the descriptor space, whose prior mean ``m`` is the map's
performance of each niche and whose kernel is Matern 5/2,
``k = s2 (1 + sqrt(5) r / rho + 5 r^2 / (3 rho^2)) exp(-sqrt(5) r / rho)`` with ``r = |x - x'|``, observed
with Gaussian noise of variance ``noise``. Its posterior is that of a zero-mean GP on the residuals
``real - m``, shifted by ``m``: ``mu(x) = m(x) + k(x, X) (K + noise I)^-1 (y - m(X))``, and the variance
does not depend on ``m``. So the residuals are a BoTorch ``SingleTaskGP`` (fixed noise, a gpytorch
``ScaleKernel(MaternKernel(nu=2.5))``, zero mean, no transforms, hyperparameters fixed as in the paper:
nothing is fitted) and the map is added back. Acquisition: UCB over the map's niches,
``mu + kappa * sigma``; stopping: the best real performance reaches ``alpha`` times the highest posterior
mean over the niches (Cully's criterion), or the budget of trials is spent.

Settings, from the ITE code (resibots/ITE ``hexa_bomean.cpp``, on limbo) and the paper's methods:
``rho = 0.4`` (``kf_maternfivehalfs::l``) in descriptor units (the hexapod's duty factors, in ``[0, 1]``),
signal variance 1 (``sigma``), noise variance 0.001 (``boptimizer::noise``), ``kappa = 0.05`` (``ucb::alpha``),
``alpha = 0.9`` (``maxpredictedvalue::ratio``), at most 20 trials (``maxiterations``). limbo stops on
``best > alpha * max mu``; here ``>=``, as the issue says "reaches".

float64 torch inside, NumPy out; deterministic (UCB ties go to the lowest niche index).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from botorch.models import SingleTaskGP
from gpytorch.kernels import MaternKernel, ScaleKernel
from gpytorch.means import ZeroMean

DTYPE = torch.float64
#: Cully et al. (2015) / resibots/ITE settings (see the module docstring).
ITE_LENGTHSCALE, ITE_SIGNAL_VARIANCE, ITE_NOISE = 0.4, 1.0, 0.001
ITE_KAPPA, ITE_ALPHA, ITE_BUDGET = 0.05, 0.9, 20
#: Niches per posterior call, each a batch of one point (a joint posterior over 4096 niches formed their
#: 4096 x 4096 covariance only to read its diagonal: 25 times slower).
POSTERIOR_CHUNK = 4096
#: Largest map and most trials one :class:`MBOA` takes.
MAX_PRIOR_NICHES, MAX_TRIALS = 100_000, 10_000


@dataclass(frozen=True)
class MBOATrial:
    """One real trial: the niche, its measured performance and what the model predicted before it.

    Attributes:
        index: Row of the prior (niche) that was tried. real: Its measured performance.
        predicted_mean, predicted_std: The posterior mean and standard deviation there before the trial.
    """

    index: int
    real: float
    predicted_mean: float
    predicted_std: float


class MBOA:
    """The GP over the behaviour map with the map as prior mean, UCB over its niches and Cully's stop.

    Args:
        prior_descriptors: ``(m, d)`` descriptors of the map's elites (``1 <= m <=`` :data:`MAX_PRIOR_NICHES`).
        prior_performance: ``(m,)`` their performance in the map (the prior mean there).
        lengthscale: Matern 5/2 length scale ``rho`` in descriptor units.
        signal_variance: The kernel's variance ``s2`` (performance units squared).
        noise: Observation noise variance.
        kappa: UCB's weight on the posterior standard deviation.
        alpha: Stop once the best real performance reaches ``alpha * max mu``.
        budget: Most trials (stop after this many).

    Raises:
        ValueError: Shapes that do not fit, non-finite values, or settings out of range.
    """

    def __init__(self, prior_descriptors: np.ndarray, prior_performance: np.ndarray, *,
                 lengthscale: float = ITE_LENGTHSCALE, signal_variance: float = ITE_SIGNAL_VARIANCE,
                 noise: float = ITE_NOISE, kappa: float = ITE_KAPPA, alpha: float = ITE_ALPHA,
                 budget: int = ITE_BUDGET) -> None:
        desc = np.asarray(prior_descriptors, dtype=np.float64)
        perf = np.asarray(prior_performance, dtype=np.float64)
        if desc.ndim != 2 or not 1 <= desc.shape[0] <= MAX_PRIOR_NICHES or desc.shape[1] < 1 or perf.shape != (
                desc.shape[0],):
            raise ValueError(f"expected prior descriptors (m, d) with 1 <= m <= {MAX_PRIOR_NICHES} and prior "
                             f"performance (m,); got shapes {desc.shape} and {perf.shape}")
        if not (np.isfinite(desc).all() and np.isfinite(perf).all()):
            raise ValueError("expected finite prior descriptors and performance; got NaN or infinite values")
        for name, v in (("lengthscale", lengthscale), ("signal_variance", signal_variance), ("noise", noise)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"expected {name} finite and > 0; got {v}")
        if not (math.isfinite(kappa) and kappa >= 0) or not 0 < alpha <= 1 or not 1 <= budget <= MAX_TRIALS:
            raise ValueError(f"expected kappa >= 0, 0 < alpha <= 1 and a budget in 1..{MAX_TRIALS}; got kappa {kappa}, "
                             f"alpha {alpha}, budget {budget}")
        self.prior_descriptors, self.prior_performance = desc, perf
        self.lengthscale, self.signal_variance, self.noise = float(lengthscale), float(signal_variance), float(noise)
        self.kappa, self.alpha, self.budget = float(kappa), float(alpha), int(budget)
        self._X = torch.as_tensor(desc, dtype=DTYPE)
        self._trials: list[MBOATrial] = []
        self._cache: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def niches(self) -> int:
        """``m``, the number of niches of the map."""
        return int(self.prior_performance.shape[0])

    @property
    def history(self) -> tuple[MBOATrial, ...]:
        """The real trials so far, in order."""
        return tuple(self._trials)

    def model(self) -> SingleTaskGP | None:
        """The BoTorch GP of the residuals ``real - prior`` at the tried niches (``None`` before any trial)."""
        if not self._trials:
            return None
        idx = [t.index for t in self._trials]
        X = self._X[idx]
        residual = torch.tensor([[t.real - self.prior_performance[t.index]] for t in self._trials], dtype=DTYPE)
        kernel = ScaleKernel(MaternKernel(nu=2.5)).to(DTYPE)
        # float64 tensors: gpytorch turns a Python float into a float32 tensor first, which rounds 0.4 by 6e-9
        kernel.base_kernel.lengthscale = torch.tensor(self.lengthscale, dtype=DTYPE)
        kernel.outputscale = torch.tensor(self.signal_variance, dtype=DTYPE)
        gp = SingleTaskGP(X, residual, train_Yvar=torch.full_like(residual, self.noise), covar_module=kernel,
                          mean_module=ZeroMean(), outcome_transform=None)
        gp.eval()
        return gp

    def posterior(self) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and standard deviation of the performance at every niche (``(m,)`` each, copies).

        Before any trial they are the map's performance and ``sqrt(signal_variance)``.
        """
        if self._cache is None:
            gp = self.model()
            if gp is None:
                mean, std = self.prior_performance.copy(), np.full(self.niches, math.sqrt(self.signal_variance))
            else:
                means, variances = [], []
                with torch.no_grad():
                    # each niche as its own batch of one point: gpytorch then forms no chunk x chunk covariance
                    for chunk in torch.split(self._X.unsqueeze(-2), POSTERIOR_CHUNK):
                        post = gp.posterior(chunk)
                        means.append(post.mean.reshape(-1))
                        variances.append(post.variance.reshape(-1))
                mean = self.prior_performance + torch.cat(means).numpy()
                std = np.sqrt(np.clip(torch.cat(variances).numpy(), 0.0, None))
            self._cache = (mean, std)
        return self._cache[0].copy(), self._cache[1].copy()

    def acquisition(self) -> np.ndarray:
        """UCB at every niche: ``mu + kappa * sigma`` (``(m,)``)."""
        mean, std = self.posterior()
        out: np.ndarray = mean + self.kappa * std
        return out

    def next(self) -> int:
        """The niche (row of the prior) to try next: the UCB maximiser, the lowest index on ties.

        With no trial yet this is the map's best niche.
        """
        return int(np.argmax(self.acquisition()))

    def observe(self, index: int, real_performance: float) -> MBOATrial:
        """Record a real trial of niche ``index`` and condition the GP on it (a niche may be tried again).

        Returns:
            The trial with the posterior mean and standard deviation predicted for it before the update.

        Raises:
            ValueError: An index outside the map, a non-finite performance, or the trial budget of
                :data:`MAX_TRIALS` spent.
        """
        if not 0 <= int(index) < self.niches or int(index) != index:
            raise ValueError(f"expected a niche index in [0, {self.niches}); got {index}")
        if not math.isfinite(real_performance):
            raise ValueError(f"expected a finite real performance; got {real_performance}")
        if len(self._trials) >= MAX_TRIALS:
            raise ValueError(f"M-BOA holds at most {MAX_TRIALS} trials")
        mean, std = self.posterior()
        trial = MBOATrial(int(index), float(real_performance), float(mean[int(index)]), float(std[int(index)]))
        self._trials.append(trial)
        self._cache = None
        return trial

    def best(self) -> MBOATrial | None:
        """The trial with the highest real performance so far (the first on ties), or ``None``."""
        return max(self._trials, key=lambda t: t.real) if self._trials else None

    def should_stop(self) -> bool:
        """Whether to stop: the budget is spent, or the best real performance is ``>= alpha * max_i mu_i``.

        Never before the first trial.
        """
        best = self.best()
        if best is None:
            return False
        if len(self._trials) >= self.budget:
            return True
        mean, _ = self.posterior()
        return best.real >= self.alpha * float(mean.max())


__all__ = ["ITE_ALPHA", "ITE_BUDGET", "ITE_KAPPA", "ITE_LENGTHSCALE", "ITE_NOISE", "ITE_SIGNAL_VARIANCE",
           "MAX_PRIOR_NICHES", "MAX_TRIALS", "MBOA", "POSTERIOR_CHUNK", "MBOATrial"]
