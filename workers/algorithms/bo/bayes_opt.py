"""Bayesian optimisation numerics: designs, GP fits, the acquisition step and posterior slices.

Place in the learning loop: the BO strategy (:mod:`workers.learner.strategies.bo`) turns a learn job
into tensors (``n x d`` parameter rows ``X`` of the finished trials, their negated total costs ``Y``,
``n x 1``, the ``2 x d`` box) and calls :func:`sobol_points` for the initial design or :func:`acquire`
for a model-based batch: a ``SingleTaskGP`` (inputs normalised to the box, outcomes standardised;
:func:`fit_gp`), then ``qLogNoisyExpectedImprovement`` (or ``qUpperConfidenceBound``) optimised for
``q`` candidates, returned as a :class:`BOStep`. :func:`posterior_slices` reads a step's model along
each parameter through the incumbent, for the monitoring and ``gplab report``.

Survival as an outcome constraint: given the fraction of its horizon each trial ran before a terminal
state (the biped's fall), a second GP models it (:func:`fit_survival`) and qLogNEI weights each
candidate's improvement by the smoothed probability that its survival exceeds :data:`SURVIVAL_FEASIBLE`.

Replicated inputs (a candidate run from several perturbed starts): every start is its own row of
``X``/``Y``, so the GP's fitted noise holds the start-to-start spread of the cost and its mean is the
expected cost over starts. For a fixed noise level, ``k`` replicates at ``x`` give the same
posterior as one observation of their mean with ``1/k`` of the noise variance, but the replicates
also tell the marginal likelihood how large that noise is. The NEI baseline and the pending points
are taken once per distinct row (:func:`unique_rows`): replicates add nothing there but cost.

Randomness comes only from the seeds in :class:`BOSeeds`. BoTorch's own restart selection and
``prune_baseline`` draw from the global torch RNG, so seeded replacements
(:func:`seeded_initial_conditions`, an explicitly seeded pruning) feed the same BoTorch calls.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, cast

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

Tensor = torch.Tensor
DTYPE = torch.float64
MC_SAMPLES = 128  # QMC base samples of the acquisition
PRUNE_SAMPLES = 1024  # QMC samples used to prune the NEI baseline
FIT_MAXITER = 200  # L-BFGS-B iterations per GP fit attempt
FIT_ATTEMPTS = 3  # first from the default initialisation, then seeded re-initialisations
ACQF_MAXITER = 200  # L-BFGS-B iterations per acquisition restart
#: Survival fraction above which a trial counts as not fallen. Below 1 on purpose: the GP's posterior at a
#: gait that survived is about 1 give or take its noise, so 1 would call even observed walkers feasible only
#: half the time; falls that matter happen early (the median over the biped's gait box: under 1 s of 10 s).
SURVIVAL_FEASIBLE = 0.9
#: Temperature of the smoothed feasibility indicator (survival-fraction units).
CONSTRAINT_ETA = 0.02
#: Points per posterior slice.
SLICE_POINTS = 41


def box_tensor(bounds: list[tuple[float, float]]) -> Tensor:
    """``2 x d`` tensor of lower and upper bounds from ``d`` ``(low, high)`` pairs."""
    return torch.tensor(bounds, dtype=DTYPE).T.contiguous()


def sobol_points(box: Tensor, n: int, seed: int, skip: int = 0) -> Tensor:
    """Points ``skip .. skip + n - 1`` of a scrambled Sobol sequence, scaled to the box.

    Args:
        box: ``2 x d`` bounds.
        n: Number of points.
        seed: Scrambling seed; the same seed continues the same sequence.
        skip: Points of the sequence already used.

    Returns:
        An ``n x d`` tensor.
    """
    engine = SobolEngine(dimension=box.shape[1], scramble=True, seed=seed)
    if skip:
        engine.fast_forward(skip)
    u = engine.draw(n, dtype=DTYPE)
    return box[0] + u * (box[1] - box[0])


def seeded_initial_conditions(
    acq_function: AcquisitionFunction,
    bounds: Tensor,
    q: int,
    num_restarts: int,
    raw_samples: int,
    options: dict[str, Any] | None = None,
    **_: Any,
) -> Tensor:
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


def unique_rows(X: Tensor) -> Tensor:
    """The distinct rows of an ``n x d`` tensor in order of first appearance (``X`` itself when all differ)."""
    seen: set[tuple[float, ...]] = set()
    keep = []
    for i, row in enumerate(X.tolist()):
        key = tuple(row)
        if key not in seen:
            seen.add(key)
            keep.append(i)
    return X if len(keep) == X.shape[0] else X[keep]


def split_kernel(model: SingleTaskGP) -> tuple[Kernel, ScaleKernel | None]:
    """The kernel holding the lengthscales and the ``ScaleKernel`` around it, if any."""
    covar = model.covar_module
    if isinstance(covar, ScaleKernel):
        return covar.base_kernel, covar
    return covar, None


def fit_gp(X: Tensor, Y: Tensor, box: Tensor, seed: int) -> tuple[SingleTaskGP, int, bool]:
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

    Lengthscales (``lengthscale_<i>``) are in normalised input units (the box is ``[0, 1]^d``);
    ``noise`` is in standardised outcome units; ``outputscale`` only with a ``ScaleKernel``.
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


# ------------------------------------------------------------------------------ survival constraint

def objective_output(Z: Tensor, X: Tensor | None = None) -> Tensor:
    """The objective of the two-output model (negated cost, survival fraction): its first output."""
    return Z[..., 0]


def survival_slack(Z: Tensor) -> Tensor:
    """Outcome constraint ``SURVIVAL_FEASIBLE - survival <= 0`` on the second output (BoTorch's sign)."""
    return SURVIVAL_FEASIBLE - Z[..., 1]


def fit_survival(X: Tensor, S: Tensor, box: Tensor, seed: int) -> tuple[SingleTaskGP, dict[str, float]]:
    """Fit the GP of the survival fraction and report it.

    Args:
        X: ``n x d`` inputs; S: ``n x 1`` survival fractions in ``[0, 1]``; box: ``2 x d`` bounds.
        seed: Seed of the fit's re-initialisations.

    Returns:
        The model and its diagnostics: :func:`gp_diagnostics` prefixed ``survival_``, plus
        ``survival_fit_attempts``, ``survival_fit_ok`` and ``n_survived`` (``S >= SURVIVAL_FEASIBLE``).
    """
    model, attempts, ok = fit_gp(X, S, box, seed)
    diagnostics = {f"survival_{k}": v for k, v in gp_diagnostics(model).items()}
    diagnostics.update({"survival_fit_attempts": float(attempts), "survival_fit_ok": float(ok),
                        "n_survived": float((S.squeeze(-1) >= SURVIVAL_FEASIBLE).sum())})
    return model, diagnostics


# --------------------------------------------------------------------------------- acquisition step

@dataclass(frozen=True)
class BOSeeds:
    """Seeds of the random streams of one acquisition step.

    Attributes:
        fit: Re-initialisations of the cost GP fit. survival_fit: Those of the survival GP fit.
        mc: QMC base samples of the acquisition. prune: QMC samples of the NEI baseline pruning.
        acqf: Raw samples and restart selection of the acquisition optimiser.
    """

    fit: int
    survival_fit: int
    mc: int
    prune: int
    acqf: int


@dataclass(frozen=True)
class BOStep:
    """The result of :func:`acquire`.

    Attributes:
        candidates: ``q x d`` candidates, inside the box.
        model: The fitted GP of the negated cost (raw inputs; it normalises them itself).
        survival_model: The fitted GP of the survival fraction, or ``None`` without the constraint.
        acquisition: The acquisition function the candidates were optimised with.
        mean_cost: ``(q,)`` posterior mean cost at the candidates.
        std_cost: ``(q,)`` posterior standard deviation of the cost there.
        incumbent_mean_cost: Posterior mean cost at the incumbent (the observed row with the largest
            ``Y``, the first on ties).
        mean_survival: ``(q,)`` posterior mean survival fraction at the candidates, or ``None``.
        diagnostics: Finite values only: :func:`gp_diagnostics` of the cost model, those of
            :func:`fit_survival`, ``fit_attempts``, ``fit_ok``, ``acq_value``, ``n_baseline``.
        n_baseline: Baseline points left after pruning (qLogNEI) or ``n`` (UCB).
        fit_attempts: Attempts of the cost GP fit. fit_ok: Whether one succeeded.
    """

    candidates: Tensor
    model: SingleTaskGP
    survival_model: SingleTaskGP | None
    acquisition: AcquisitionFunction
    mean_cost: Tensor
    std_cost: Tensor
    incumbent_mean_cost: float
    mean_survival: Tensor | None
    diagnostics: dict[str, float]
    n_baseline: int
    fit_attempts: int
    fit_ok: bool


def acquire(X: Tensor, Y: Tensor, box: Tensor, q: int, *, seeds: BOSeeds, pending: Tensor | None = None,
            acquisition: Literal["qlognei", "ucb"] = "qlognei", ucb_beta: float = 2.0, num_restarts: int = 8,
            raw_samples: int = 256, survival: Tensor | None = None, incumbent: int | None = None) -> BOStep:
    """Fit the model(s), build the acquisition and optimise it for ``q`` candidates.

    Args:
        X: ``n x d`` observed inputs (raw units, ``n >= 1``).
        Y: ``n x 1`` outcomes to maximise (the negated costs).
        box: ``2 x d`` bounds of the search.
        q: Candidates to propose.
        seeds: Seeds of every random stream of the step.
        pending: ``m x d`` inputs already proposed but not yet observed, or ``None``.
        acquisition: ``"qlognei"`` (noisy log-EI, pruned baseline) or ``"ucb"`` (``qUpperConfidenceBound``).
        ucb_beta: UCB's exploration weight. num_restarts, raw_samples: Restarts and raw Sobol q-batches
            of the acquisition optimiser.
        survival: ``n x 1`` survival fractions in ``[0, 1]`` to constrain on (qLogNEI only), or ``None``.
        incumbent: Row of ``X`` whose posterior mean cost is reported as the incumbent's (with
            replicated rows: a row of the candidate with the best mean); ``None``: the row with the
            largest ``Y``.

    Returns:
        The :class:`BOStep`.

    Raises:
        ValueError: Shapes that do not fit, an ``incumbent`` outside ``[0, n)``, or ``survival`` with UCB.
    """
    n, d = X.shape
    bad_pending = pending is not None and (pending.dim() != 2 or pending.shape[1] != d)
    if (n < 1 or box.shape != (2, d) or Y.shape != (n, 1) or (survival is not None and survival.shape != (n, 1))
            or bad_pending):
        got = {"X": X, "Y": Y, "box": box, "survival": survival, "pending": pending}
        raise ValueError("expected X (n, d), Y (n, 1), box (2, d), survival (n, 1), pending (m, d); got "
                         + ", ".join(f"{k} {tuple(v.shape)}" for k, v in got.items() if v is not None))
    if incumbent is not None and not 0 <= incumbent < n:
        raise ValueError(f"incumbent row {incumbent} is outside the {n} observations")
    if survival is not None and acquisition != "qlognei":
        raise ValueError("a survival constraint needs acquisition 'qlognei' (UCB takes no outcome constraint)")
    model, attempts, ok = fit_gp(X, Y, box, seeds.fit)
    acq_model: SingleTaskGP | ModelListGP = model
    objective: GenericMCObjective | None = None
    constraints: list[Callable[[Tensor], Tensor]] | None = None
    survival_model: SingleTaskGP | None = None
    survival_diag: dict[str, float] = {}
    if survival is not None:
        survival_model, survival_diag = fit_survival(X, survival, box, seeds.survival_fit)
        acq_model = ModelListGP(model, survival_model)
        objective = GenericMCObjective(objective_output)
        constraints = [survival_slack]
    sampler = SobolQMCNormalSampler(sample_shape=torch.Size([MC_SAMPLES]), seed=seeds.mc)
    pending_rows = None if pending is None else unique_rows(pending)
    n_baseline = n
    acq: AcquisitionFunction
    if acquisition == "qlognei":
        prune_sampler = SobolQMCNormalSampler(sample_shape=torch.Size([PRUNE_SAMPLES]), seed=seeds.prune)
        baseline = prune_inferior_points(acq_model, unique_rows(X), objective=objective, constraints=constraints,
                                         sampler=prune_sampler)
        n_baseline = baseline.shape[0]
        acq = qLogNoisyExpectedImprovement(
            acq_model, X_baseline=baseline, sampler=sampler, objective=objective, X_pending=pending_rows,
            constraints=constraints, eta=CONSTRAINT_ETA, prune_baseline=False,
        )
    else:
        acq = qUpperConfidenceBound(model, beta=ucb_beta, sampler=sampler, X_pending=pending_rows)
    candidates, acq_value = optimize_acqf(
        acq, bounds=box, q=q, num_restarts=num_restarts, raw_samples=raw_samples,
        options={"seed": seeds.acqf, "maxiter": ACQF_MAXITER},
        ic_generator=cast(TGenInitialConditions, seeded_initial_conditions),
        retry_on_optimization_warning=False,
    )
    candidates = torch.minimum(torch.maximum(candidates.detach(), box[0]), box[1])
    b = int(torch.argmax(Y.squeeze(-1))) if incumbent is None else incumbent
    with torch.no_grad():
        post = model.posterior(torch.cat([candidates, X[b : b + 1]]))
        mean = -post.mean.squeeze(-1)
        std = post.variance.clamp_min(0.0).sqrt().squeeze(-1)
        mean_survival = None if survival_model is None else survival_model.posterior(candidates).mean.squeeze(-1)
    value = float(acq_value.detach().reshape(-1)[0]) if acq_value is not None else math.nan
    diagnostics = {**gp_diagnostics(model), **survival_diag, "fit_attempts": float(attempts), "fit_ok": float(ok),
                   "acq_value": value, "n_baseline": float(n_baseline)}
    return BOStep(
        candidates=candidates, model=model, survival_model=survival_model, acquisition=acq,
        mean_cost=mean[:q], std_cost=std[:q], incumbent_mean_cost=float(mean[q]), mean_survival=mean_survival,
        diagnostics={k: v for k, v in diagnostics.items() if math.isfinite(v)}, n_baseline=int(n_baseline),
        fit_attempts=attempts, fit_ok=ok,
    )


# -------------------------------------------------------------------------------- posterior slices

def _finite(values: Tensor) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in values.detach().reshape(-1).tolist()]


def posterior_slices(step: BOStep, box: Tensor, incumbent: Tensor, n: int = SLICE_POINTS) -> dict[str, Any]:
    """Posterior cost mean and std and the acquisition along each parameter through the incumbent.

    Slice ``i`` varies ``x_i`` over its bounds, the others stay at the incumbent; costs are the negated
    outputs of ``step.model``; the acquisition scores each point as a single candidate (one that cannot
    leaves ``None``). No randomness: the acquisition's MC base samples are fixed.

    Args:
        step: The acquisition step whose model and acquisition are read.
        box: ``2 x d`` bounds.
        incumbent: ``(d,)`` parameters of the best observed trial.
        n: Points per slice.

    Returns:
        JSON-able: ``{"incumbent": [d], "incumbent_mean_cost": float, "points": n, "dims": [{"index",
        "low", "high", "x", "mean_cost", "std_cost", "acquisition"} per parameter]}`` with lists of
        ``n`` floats; non-finite values are ``None``.
    """
    model, acquisition = step.model, step.acquisition
    x0 = incumbent.detach().reshape(-1).to(box)
    grid = torch.linspace(0.0, 1.0, n, dtype=box.dtype)
    dims = []
    with torch.no_grad():
        for i in range(x0.shape[0]):
            X = x0.repeat(n, 1)
            X[:, i] = box[0, i] + grid * (box[1, i] - box[0, i])
            post = model.posterior(X)
            mean = -post.mean.reshape(-1)
            std = post.variance.clamp_min(0.0).sqrt().reshape(-1)
            try:
                acq = acquisition(X.unsqueeze(1))
            except Exception:  # an acquisition that cannot score single points leaves the panel empty
                acq = torch.full((n,), math.nan, dtype=box.dtype)
            dims.append({"index": i, "low": float(box[0, i]), "high": float(box[1, i]), "x": _finite(X[:, i]),
                         "mean_cost": _finite(mean), "std_cost": _finite(std), "acquisition": _finite(acq)})
        at = model.posterior(x0.unsqueeze(0))
    return {"incumbent": x0.tolist(), "incumbent_mean_cost": _finite(-at.mean.reshape(-1)[:1])[0], "points": n,
            "dims": dims}


__all__ = ["ACQF_MAXITER", "CONSTRAINT_ETA", "FIT_ATTEMPTS", "FIT_MAXITER", "MC_SAMPLES", "PRUNE_SAMPLES",
           "SLICE_POINTS", "SURVIVAL_FEASIBLE", "BOSeeds", "BOStep", "acquire", "box_tensor", "fit_gp", "fit_survival",
           "gp_diagnostics", "objective_output", "posterior_slices", "seeded_initial_conditions", "sobol_points",
           "split_kernel", "survival_slack", "unique_rows"]
