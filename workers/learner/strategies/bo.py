"""Bayesian optimisation of linear-feedback gains (``algorithm.kind == "bo"``, step 5 of the loop).

Iteration 0 (or a job without trials) gets ``initial_trials`` scrambled Sobol points in the box.
Later jobs fit a BoTorch ``SingleTaskGP`` (inputs normalised to the box, outcomes standardised) to the
negated total costs of the successful trials, and optimise ``qLogNoisyExpectedImprovement`` (or
``qUpperConfidenceBound``) for ``q = min(batch_size, parallelism, remaining_trials)`` candidates.
With fewer than two usable observations the Sobol sequence continues instead.

Falls as an outcome (``survival_constraint``). A trial can end early in a terminal state (the biped's
fall); ``result.steps`` then counts the steps before it. With ``survival_constraint`` a second
``SingleTaskGP`` models the *survival fraction* ``steps / round(duration_s / dt)`` (1 for a trial that
ran to the end) and qLogNEI becomes constrained: a candidate's improvement is weighted by the
posterior probability that its survival fraction exceeds :data:`SURVIVAL_FEASIBLE` (BoTorch's smoothed
feasibility indicator, temperature :data:`CONSTRAINT_ETA`). So BO knows which gaits fall and how
early, instead of seeing falls only through the cost; the graded survival outcome gives it a slope
towards gaits that stay up even while every observed gait falls.

Determinism without global seeds: every random stream (Sobol scrambling, MC base samples, baseline
pruning, raw samples and restart selection of the acquisition optimiser, refit initialisations) is
seeded from ``(spec.seed, iteration)``. BoTorch's built-in restart selection and ``prune_baseline``
draw from the global torch RNG, so the pruning and the initial-condition generator here are seeded
replacements that feed the same BoTorch calls.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any, cast

import torch
from botorch.acquisition.acquisition import AcquisitionFunction
from botorch.acquisition.logei import qLogNoisyExpectedImprovement
from botorch.acquisition.monte_carlo import qUpperConfidenceBound
from botorch.acquisition.objective import GenericMCObjective
from botorch.acquisition.utils import prune_inferior_points
from botorch.exceptions.errors import ModelFittingError
from botorch.fit import fit_gpytorch_mll
from botorch.models import SingleTaskGP
from botorch.models.model_list_gp_regression import ModelListGP
from botorch.models.transforms import Normalize, Standardize
from botorch.optim.initializers import TGenInitialConditions
from botorch.optim.optimize import optimize_acqf
from botorch.sampling.normal import SobolQMCNormalSampler
from botorch.utils.sampling import draw_sobol_samples
from gpytorch.kernels import Kernel, ScaleKernel
from gpytorch.mlls import ExactMarginalLogLikelihood
from linear_operator.utils.errors import NotPSDError
from torch.quasirandom import SobolEngine

from schemas.messages import LearnJob, Proposal, TrialRecord
from schemas.specs import BOConfig
from workers.learner.strategies.base import (
    Observations,
    Strategy,
    TrialData,
    collect_observations,
    make_trials,
    observation_summary,
    stop_proposal,
    stream_seed,
)

DTYPE = torch.float64
MC_SAMPLES = 128  # QMC base samples of the acquisition
PRUNE_SAMPLES = 1024  # QMC samples used to prune the NEI baseline
FIT_MAXITER = 200  # L-BFGS-B iterations per GP fit attempt
FIT_ATTEMPTS = 3  # first from the default initialisation, then seeded re-initialisations
ACQF_MAXITER = 200  # L-BFGS-B iterations per acquisition restart
#: Survival fraction above which a trial counts as not fallen under ``survival_constraint``. Below 1 on
#: purpose: the GP's posterior at a gait that survived is about 1 give or take its noise, so a
#: threshold of 1 would call even observed walkers feasible only half the time; falls that matter
#: happen early (the median fall over the biped's gait box comes after under 1 s of a 10 s trial).
SURVIVAL_FEASIBLE = 0.9
#: Temperature of the smoothed feasibility indicator (survival-fraction units).
CONSTRAINT_ETA = 0.02


def objective_output(Z: torch.Tensor, X: torch.Tensor | None = None) -> torch.Tensor:
    """The objective of the two-output model (negated cost, survival fraction): its first output."""
    return Z[..., 0]


def survival_slack(Z: torch.Tensor) -> torch.Tensor:
    """Outcome constraint ``SURVIVAL_FEASIBLE - survival <= 0`` on the second output (BoTorch's sign)."""
    return SURVIVAL_FEASIBLE - Z[..., 1]


def survival_fractions(trials: list[TrialRecord], indices: list[int], horizon: int) -> list[float]:
    """Fraction of its ``horizon`` control steps each trial in ``indices`` ran before it ended.

    Args:
        trials: The job's trials (each index in ``indices`` must be among them, with a result).
        indices: Trial indices of the observations, in observation order.
        horizon: Control steps of a full trial, ``round(duration_s / dt)``.

    Returns:
        One fraction in ``[0, 1]`` per index: 1 for a trial that ran to the end, less for one a
        terminal state (a fall) ended early.

    Raises:
        ValueError: if ``horizon`` is not positive or an index has no result.
    """
    if horizon < 1:
        raise ValueError(f"a trial needs at least one control step, got horizon {horizon}")
    by_index = {t.index: t for t in trials}
    out = []
    for i in indices:
        r = by_index[i].result if i in by_index else None
        if r is None:
            raise ValueError(f"trial {i} has no result to read its survival from")
        out.append(min(max(r.steps / horizon, 0.0), 1.0))
    return out


def box_tensor(bounds: list[tuple[float, float]]) -> torch.Tensor:
    """``2 x d`` tensor of lower and upper bounds from ``d`` ``(low, high)`` pairs."""
    return torch.tensor(bounds, dtype=DTYPE).T.contiguous()


def sobol_points(box: torch.Tensor, n: int, seed: int, skip: int = 0) -> torch.Tensor:
    """Points ``skip .. skip + n - 1`` of a scrambled Sobol sequence, scaled to the box.

    Args:
        box: ``2 x d`` bounds.
        n: Number of points.
        seed: Scrambling seed; the same seed continues the same sequence.
        skip: Points of the sequence already used.

    Returns:
        An ``n x d`` tensor.
    """
    engine = SobolEngine(dimension=box.shape[1], scramble=True, seed=seed)  # type: ignore[no-untyped-call]
    if skip:
        engine.fast_forward(skip)  # type: ignore[no-untyped-call]
    u = engine.draw(n, dtype=DTYPE)
    return box[0] + u * (box[1] - box[0])


def seeded_initial_conditions(
    acq_function: AcquisitionFunction,
    bounds: torch.Tensor,
    q: int,
    num_restarts: int,
    raw_samples: int,
    options: dict[str, Any] | None = None,
    **_: Any,
) -> torch.Tensor:
    """Restart points for ``optimize_acqf`` (an ``ic_generator``) that use only the given seed.

    Draws ``raw_samples`` Sobol q-batches (``seed = options["seed"]``), evaluates the acquisition and
    keeps ``num_restarts`` of them by Boltzmann sampling on the standardised values (always keeping
    the best), with a ``torch.Generator`` seeded from the same seed.

    Returns:
        A ``num_restarts x q x d`` tensor.
    """
    seed = int((options or {})["seed"])
    X = draw_sobol_samples(bounds=bounds, n=raw_samples, q=q, seed=seed)  # raw x q x d
    with torch.no_grad():
        vals = torch.cat([acq_function(x) for x in torch.split(X, 64)])
    if num_restarts >= X.shape[0]:
        return X
    vals = torch.nan_to_num(vals, nan=-math.inf)
    finite = torch.isfinite(vals)
    if not finite.any():
        weights = torch.ones_like(vals)
    else:
        v = vals[finite]
        z = (vals - v.mean()) / v.std().clamp_min(1e-9) if v.numel() > 1 else torch.zeros_like(vals)
        weights = torch.where(finite, torch.exp(z.clamp(-30.0, 30.0)), torch.zeros_like(vals))
        if int((weights > 0).sum()) < num_restarts:
            weights = torch.where(finite, weights, torch.full_like(weights, 1e-12))
    gen = torch.Generator().manual_seed(seed + 1)
    idx = torch.multinomial(weights, num_restarts, replacement=False, generator=gen)
    best = int(torch.argmax(vals))
    if best not in idx.tolist():
        idx[-1] = best
    return X[idx]


def split_kernel(model: SingleTaskGP) -> tuple[Kernel, ScaleKernel | None]:
    """The kernel holding the lengthscales and the ``ScaleKernel`` around it, if any."""
    covar = model.covar_module
    if isinstance(covar, ScaleKernel):
        return covar.base_kernel, covar
    return covar, None


def fit_gp(X: torch.Tensor, Y: torch.Tensor, box: torch.Tensor, seed: int) -> tuple[SingleTaskGP, int, bool]:
    """Fit a ``SingleTaskGP`` by maximum marginal likelihood (MAP with BoTorch's default priors).

    The first attempt starts from BoTorch's default hyperparameters; failed attempts restart from
    lengthscales and noise drawn with a generator seeded by ``seed`` (never the global RNG).

    Args:
        X: ``n x d`` inputs (raw units).
        Y: ``n x 1`` outcomes to maximise.
        box: ``2 x d`` bounds the inputs are normalised to.
        seed: Seed of the re-initialisations.

    Returns:
        The model in eval mode, the number of fit attempts, whether one succeeded.
    """
    d = X.shape[1]
    model = SingleTaskGP(X, Y, input_transform=Normalize(d=d, bounds=box), outcome_transform=Standardize(m=1))
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    gen = torch.Generator().manual_seed(seed)
    kernel, _ = split_kernel(model)
    for attempt in range(1, FIT_ATTEMPTS + 1):
        if attempt > 1:
            log_ls = torch.empty(1, d, dtype=DTYPE).uniform_(math.log(0.05), math.log(2.0), generator=gen)
            kernel.lengthscale = log_ls.exp()
            log_noise = torch.empty(1, dtype=DTYPE).uniform_(math.log(1e-4), math.log(1e-1), generator=gen)
            model.likelihood.noise = log_noise.exp()
        try:
            fit_gpytorch_mll(mll, optimizer_kwargs={"options": {"maxiter": FIT_MAXITER}}, max_attempts=1)
        except (ModelFittingError, NotPSDError):
            continue
        return model, attempt, True
    model.eval()
    return model, FIT_ATTEMPTS, False


def gp_diagnostics(model: SingleTaskGP) -> dict[str, float]:
    """Hyperparameters and the marginal log likelihood (per datum, standardised outcomes, with priors).

    Lengthscales are in normalised input units (the box is ``[0, 1]^d``); ``noise`` is in standardised
    outcome units.
    """
    out: dict[str, float] = {}
    kernel, scale = split_kernel(model)
    if scale is not None:
        out["outputscale"] = float(scale.outputscale)
    for i, ls in enumerate(kernel.lengthscale.detach().reshape(-1).tolist()):
        out[f"lengthscale_{i}"] = float(ls)
    out["noise"] = float(model.likelihood.noise.detach().reshape(-1)[0])
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    mll.train()
    with torch.no_grad():
        inputs = model.train_inputs
        out["mll"] = float(mll(model(*inputs), model.train_targets, *inputs))
    mll.eval()
    return out


class BOStrategy(Strategy):
    """Batch Bayesian optimisation with a GP surrogate of the trial cost."""

    kind = "bo"
    #: Optional ``hook(model, acquisition, box, incumbent) -> dict`` called after the acquisition is
    #: optimised; its result becomes ``predictions["slices"]`` (the learner sets it for monitoring).
    slice_hook: Callable[[SingleTaskGP, AcquisitionFunction, torch.Tensor, torch.Tensor], dict[str, Any]] | None = None

    def propose(self, job: LearnJob, data: TrialData | None = None) -> Proposal:
        """Propose the initial Sobol design or the next acquisition-optimal batch.

        Args:
            job: The learn job; its ``spec.algorithm`` must be a :class:`BOConfig`.
            data: Unused (BO needs only the trial summaries).

        Returns:
            The proposal; ``stop=True`` with no trials when the budget is spent.
        """
        self.check_kind(job)
        config = job.spec.algorithm
        assert isinstance(config, BOConfig)
        if job.remaining_trials <= 0:
            return stop_proposal(job, self.kind)
        box = box_tensor(config.bounds)
        sobol_seed = stream_seed(job.spec.seed, 0, "bo.sobol")  # one sequence per experiment
        obs = collect_observations(job.trials, box.shape[1])
        diagnostics, predictions = observation_summary(obs)

        if job.iteration == 0 or not job.trials:
            n = min(config.initial_trials, job.remaining_trials)
            X = sobol_points(box, n, sobol_seed, skip=len(job.trials))
            return self._proposal(job, X, diagnostics, predictions, f"bo: initial Sobol design of {n}")

        q = min(config.batch_size, job.parallelism, job.remaining_trials)
        if len(obs) < 2:
            X = sobol_points(box, q, sobol_seed, skip=len(job.trials))
            message = f"bo: {len(obs)} usable observation(s), {q} more Sobol point(s)"
            return self._proposal(job, X, diagnostics, predictions, message)

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            X, extra = self._acquire(job, config, obs, box, q)
        diagnostics.update(extra.pop("diagnostics"))
        diagnostics["warnings"] = float(len(caught))
        incumbent_mean = extra.pop("incumbent_posterior_mean_cost")
        predictions.update(extra)
        predictions["incumbent"]["posterior_mean_cost"] = incumbent_mean
        message = (
            f"bo: {q} candidate(s) from {config.acquisition} on {len(obs)} observations"
            + (f" ({obs.excluded} excluded)" if obs.excluded else "")
        )
        proposal = self._proposal(job, X, diagnostics, predictions, message)
        proposal.expected_cost_before = incumbent_mean
        proposal.expected_cost_after = min(extra["posterior_mean_cost"])
        return proposal

    def _acquire(
        self, job: LearnJob, config: BOConfig, obs: Observations, box: torch.Tensor, q: int
    ) -> tuple[torch.Tensor, dict[str, Any]]:
        """Fit the GP and optimise the acquisition; return ``q x d`` candidates and report entries."""
        seed, it = job.spec.seed, job.iteration
        X = torch.tensor(obs.X, dtype=DTYPE)
        Y = -torch.tensor(obs.costs, dtype=DTYPE).unsqueeze(-1)
        X_pending = torch.tensor(obs.pending, dtype=DTYPE) if obs.pending else None
        model, attempts, ok = fit_gp(X, Y, box, stream_seed(seed, it, "bo.fit"))
        acq_model: SingleTaskGP | ModelListGP = model
        objective: GenericMCObjective | None = None
        constraints: list[Callable[[torch.Tensor], torch.Tensor]] | None = None
        survival_model: SingleTaskGP | None = None
        survival_diag: dict[str, float] = {}
        if config.survival_constraint:
            horizon = job.spec.task.steps(job.spec.robot.dt)
            S = torch.tensor(survival_fractions(job.trials, obs.indices, horizon), dtype=DTYPE).unsqueeze(-1)
            survival_model, s_attempts, s_ok = fit_gp(X, S, box, stream_seed(seed, it, "bo.fit.survival"))
            acq_model = ModelListGP(model, survival_model)
            objective = GenericMCObjective(objective_output)
            constraints = [survival_slack]
            survival_diag = {f"survival_{k}": v for k, v in gp_diagnostics(survival_model).items()}
            survival_diag.update({"survival_fit_attempts": float(s_attempts), "survival_fit_ok": float(s_ok),
                                  "n_survived": float((S.squeeze(-1) >= SURVIVAL_FEASIBLE).sum())})
        sampler = SobolQMCNormalSampler(
            sample_shape=torch.Size([MC_SAMPLES]), seed=stream_seed(seed, it, "bo.mc")
        )
        n_baseline = X.shape[0]
        acq: AcquisitionFunction
        if config.acquisition == "qlognei":
            prune_sampler = SobolQMCNormalSampler(
                sample_shape=torch.Size([PRUNE_SAMPLES]), seed=stream_seed(seed, it, "bo.prune")
            )
            baseline = prune_inferior_points(acq_model, X, objective=objective, constraints=constraints,
                                             sampler=prune_sampler)
            n_baseline = baseline.shape[0]
            acq = qLogNoisyExpectedImprovement(
                acq_model, X_baseline=baseline, sampler=sampler, objective=objective, X_pending=X_pending,
                constraints=constraints, eta=CONSTRAINT_ETA, prune_baseline=False,
            )
        else:
            acq = qUpperConfidenceBound(model, beta=config.ucb_beta, sampler=sampler, X_pending=X_pending)
        candidates, acq_value = optimize_acqf(
            acq,
            bounds=box,
            q=q,
            num_restarts=config.num_restarts,
            raw_samples=config.raw_samples,
            options={"seed": stream_seed(seed, it, "bo.acqf"), "maxiter": ACQF_MAXITER},
            ic_generator=cast(TGenInitialConditions, seeded_initial_conditions),
            retry_on_optimization_warning=False,
        )
        candidates = torch.minimum(torch.maximum(candidates.detach(), box[0]), box[1])
        b = obs.best()
        assert b is not None
        with torch.no_grad():
            post = model.posterior(torch.cat([candidates, X[b : b + 1]]))
            mean = (-post.mean.squeeze(-1)).tolist()
            std = post.variance.clamp_min(0.0).sqrt().squeeze(-1).tolist()
            survival = None if survival_model is None else survival_model.posterior(candidates).mean.squeeze(-1)
        diagnostics = gp_diagnostics(model)
        diagnostics.update(survival_diag)
        diagnostics.update(
            {
                "fit_attempts": float(attempts),
                "fit_ok": float(ok),
                "acq_value": float(acq_value.detach().reshape(-1)[0]) if acq_value is not None else math.nan,
                "n_baseline": float(n_baseline),
            }
        )
        extra: dict[str, Any] = {
            "diagnostics": {k: v for k, v in diagnostics.items() if math.isfinite(v)},
            "acquisition": config.acquisition,
            "candidates": candidates.tolist(),
            "posterior_mean_cost": mean[:q],
            "posterior_std_cost": std[:q],
            "incumbent_posterior_mean_cost": mean[q],
        }
        if survival is not None:
            extra["posterior_mean_survival"] = survival.tolist()
        if self.slice_hook is not None:
            extra["slices"] = self.slice_hook(model, acq, box, X[b])
        return candidates, extra

    def _proposal(
        self,
        job: LearnJob,
        X: torch.Tensor,
        diagnostics: dict[str, float],
        predictions: dict[str, Any],
        message: str,
    ) -> Proposal:
        """Wrap ``n x d`` parameter rows into the proposal for ``job``."""
        rows = X.tolist()
        predictions.setdefault("candidates", rows)
        return Proposal(
            iteration=job.iteration,
            trials=make_trials(rows, job.spec, job.iteration),
            message=message,
            diagnostics=diagnostics,
            predictions=predictions,
        )
