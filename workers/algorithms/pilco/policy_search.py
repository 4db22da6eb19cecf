"""PILCO long-term prediction and gradient-based policy search.

Place in the learning loop: given the trained ``GPDynamics`` (or any object with
``moments(m, s) -> (M, S, V)`` on inputs ``[phi(x), u]`` and outputs ``x_{t+1} - x_t``),
a policy and the initial state distribution ``N(m0, s0)``, ``optimise_policy``
minimises the predicted expected cost ``J = sum_{t=1..H} E[c(x_t)]`` and returns
the best policy, which the learner ships to the simulation workers. Given candidate
starts (``fresh_starts``: new initial policies drawn like the first one), it first
screens them beside the warm start with a short batched L-BFGS
(``screen_policies``, on ``batch.batched_total_cost``) and continues the one
with the best predicted ``J``.

One step (``propagate``, after propagated.m) builds a joint Gaussian over
``[x, trig(x), u, delta]``:

1. ``x ~ N(m, s)`` → joint with ``trig(x)`` (gTrig.m);
2. the policy sees ``phi = [non-angle x, trig]`` (optionally with observation
   noise added to ``s``) → ``u`` moments and ``cov[(x, trig), u]`` via ``C``;
3. the dynamics GP at ``[phi, u]`` → ``delta`` moments and cross terms via ``V``;
4. ``x' = x + delta``: ``m' = m + M``, ``s' = s + S + cov[x, delta] + cov[x, delta]^T``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from workers.algorithms.costs import ExpectedCost, JointCost
from workers.algorithms.gp.features import (
    append_gaussian,
    check_gaussian,
    columns,
    feature_index,
    joint_with_trig,
    take,
)
from workers.algorithms.gp.predictor import DynamicsModel
from workers.algorithms.pilco.batch import batched_total_cost
from workers.algorithms.pilco.policies import LinearPolicy, Policy, RBFPolicy

Tensor = torch.Tensor


def propagate(m: Tensor, s: Tensor, dynamics: DynamicsModel, policy: Policy,
              angle_idx: Sequence[int] | None = None, obs_noise_var: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """One step of moment-matched long-term prediction.

    Args:
        m: ``(S,)`` state mean; s: ``(S, S)`` state covariance.
        dynamics: model of ``x_{t+1} - x_t`` on inputs ``[phi(x_t), u_t]`` (``D = S + A + U``, ``E = S``).
        policy: policy whose ``angle_idx`` defines ``phi``.
        angle_idx: optional check; must equal ``policy.angle_idx`` when given.
        obs_noise_var: optional ``(S,)`` variance of the state measurement the policy acts on.

    Returns:
        Next-state mean ``(S,)`` and covariance ``(S, S)``.
    """
    check_gaussian(m, s, policy.state_dim, "state")
    if angle_idx is not None and tuple(int(a) for a in angle_idx) != policy.angle_idx:
        raise ValueError(f"angle_idx {list(angle_idx)} differs from the policy's {list(policy.angle_idx)}")
    _check_obs_noise(obs_noise_var, m.shape[0])
    s = 0.5 * (s + s.T)
    mz, sz, _ = joint_with_trig(m, s, policy.angle_idx)
    return _step(m, s, mz, sz, dynamics, policy, obs_noise_var)


def _check_obs_noise(obs_noise_var: Tensor | None, sdim: int) -> None:
    if obs_noise_var is not None and obs_noise_var.shape != (sdim,):
        raise ValueError(f"obs_noise_var must have shape ({sdim},), got {tuple(obs_noise_var.shape)}")


def _step(m: Tensor, s: Tensor, mz: Tensor, sz: Tensor, dynamics: DynamicsModel, policy: Policy,
          obs_noise_var: Tensor | None) -> tuple[Tensor, Tensor]:
    """:func:`propagate` from the state's trig joint ``(mz, sz)`` (checked inputs, symmetric ``s``)."""
    sdim, angles = m.shape[0], policy.angle_idx
    f = feature_index(sdim, angles)
    if obs_noise_var is None:
        mu, su, cu = policy.moments_features(*take(mz, sz, f))
    else:
        mn, sn, _ = joint_with_trig(m, s + torch.diag(obs_noise_var), angles)
        mu, su, cu = policy.moments_features(*take(mn, sn, f))
    mz, sz = append_gaussian(mz, sz, f, mu, su, cu)
    zdim = sdim + 2 * len(angles)
    din = f + list(range(zdim, zdim + policy.action_dim))
    md, sd, vd = dynamics.moments(*take(mz, sz, din))
    if md.shape != (sdim,):
        raise ValueError(f"dynamics must predict {sdim} state differences, got shape {tuple(md.shape)}")
    cxd = columns(sz[:sdim], din) @ vd  # cov[x, delta]
    s_next = s + sd + cxd + cxd.T
    return m + md, 0.5 * (s_next + s_next.T)


@dataclass(frozen=True, eq=False)
class RolloutPrediction:
    """Predicted trajectory.

    Attributes:
        means: ``(H + 1, S)``, ``means[0] = m0``.
        covs: ``(H + 1, S, S)``.
        costs: ``(H,)``, ``costs[t - 1] = E[c(x_t)]`` for ``t = 1..H`` (the initial state is not charged).
        total: scalar ``J = costs.sum()``.
    """

    means: Tensor
    covs: Tensor
    costs: Tensor
    total: Tensor

    def detach(self) -> RolloutPrediction:
        return RolloutPrediction(self.means.detach(), self.covs.detach(), self.costs.detach(), self.total.detach())


def rollout_prediction(m0: Tensor, s0: Tensor, dynamics: DynamicsModel, policy: Policy, horizon: int,
                       cost: ExpectedCost, obs_noise_var: Tensor | None = None) -> RolloutPrediction:
    """Propagate ``N(m0, s0)`` for ``horizon`` steps and evaluate the expected cost.

    Args:
        m0: ``(S,)``; s0: ``(S, S)``; horizon: ``H >= 1``; see ``propagate`` for the rest.

    Returns:
        ``RolloutPrediction`` (differentiable in the policy parameters).
    """
    check_gaussian(m0, s0, policy.state_dim, "initial state")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    _check_obs_noise(obs_noise_var, m0.shape[0])
    # a cost on the same trig joint as the policy's (the cart-pole's) shares it: computed once per state
    joint = cost if isinstance(cost, JointCost) and cost.joint_angles == policy.angle_idx else None
    means, covs, costs = [m0], [0.5 * (s0 + s0.T)], []
    mz, sz, _ = joint_with_trig(means[0], covs[0], policy.angle_idx)
    for _ in range(horizon):
        m, s = _step(means[-1], covs[-1], mz, sz, dynamics, policy, obs_noise_var)
        means.append(m)
        covs.append(s)
        mz, sz, _ = joint_with_trig(m, s, policy.angle_idx)
        costs.append(joint.expected_joint(m, s, mz, sz) if joint is not None else cost.expected(m, s))
    c = torch.stack(costs)
    return RolloutPrediction(torch.stack(means), torch.stack(covs), c, c.sum())


@dataclass(frozen=True, eq=False)
class PolicyOptResult:
    """Outcome of ``optimise_policy``.

    Attributes:
        policy: best policy found (detached parameters).
        J_before: predicted ``J`` of the initial policy.
        J_after: predicted ``J`` of ``policy`` (``<= J_before``).
        prediction: predicted trajectory of ``policy``.
        restart_J: best ``J`` reached by each restart (``inf`` when a restart failed).
        evaluations: number of objective/gradient evaluations (a batched screen's evaluation counts once).
        screen_J: best ``J`` each screened start reached (empty without a screen).
        chosen: index of the screened start that was continued (``-1`` without a screen).
    """

    policy: Policy
    J_before: float
    J_after: float
    prediction: RolloutPrediction
    restart_J: list[float]
    evaluations: int
    screen_J: list[float] = dataclasses.field(default_factory=list)
    chosen: int = -1


@dataclass(frozen=True, eq=False)
class ScreenResult:
    """Outcome of ``screen_policies``.

    Attributes:
        thetas: ``(B, P)`` the best parameters each start reached (the start itself when nothing better).
        J: ``(B,)`` their predicted ``J`` (``inf`` where no finite ``J`` was seen).
        evaluations: batched objective/gradient evaluations.
    """

    thetas: Tensor
    J: Tensor
    evaluations: int


def fresh_starts(policy: Policy, m0: Tensor, s0: Tensor, count: int, generator: torch.Generator) -> Tensor:
    """``count`` new initial policies shaped like ``policy``, as flat rows ``(count, P)``.

    An RBF policy's are :meth:`RBFPolicy.initial` draws (centres from ``p(x0) = N(m0, s0)``, small random
    targets, unit lengthscales); a linear policy's have ``W ~ 0.1 N(0, 1)`` and zero bias. Everything comes
    from ``generator``.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    check_gaussian(m0, s0, policy.state_dim, "initial state")
    rows = []
    for _ in range(count):
        if isinstance(policy, RBFPolicy):
            new: Policy = RBFPolicy.initial(m0, s0, policy.u_max, policy.centres.shape[0], generator,
                                            angle_idx=policy.angle_idx)
        elif isinstance(policy, LinearPolicy):
            new = LinearPolicy.initial(policy.state_dim, policy.u_max, policy.angle_idx, generator, scale=0.1)
        else:
            raise TypeError(f"no fresh starts for a {type(policy).__name__}")
        rows.append(new.to_flat())
    return torch.stack(rows)


def screen_policies(policy: Policy, starts: Tensor, dynamics: DynamicsModel, m0: Tensor, s0: Tensor,
                    cost: ExpectedCost, horizon: int, iterations: int = 10,
                    obs_noise_var: Tensor | None = None) -> ScreenResult:
    """A short L-BFGS from every start at once, on ``sum_b J(theta_b)`` (separable: each row's gradient is its
    own ``J``'s), each ``J`` evaluated in one batched pass; the best parameters seen per row are kept.

    Args:
        policy: template of the starts (kind, shape, fixed hyperparameters).
        starts: ``(B, P)`` flat starting parameters.
        iterations: L-BFGS iteration budget (strong Wolfe).
        dynamics, m0, s0, cost, horizon, obs_noise_var: see ``rollout_prediction``.

    Returns:
        ``ScreenResult``.
    """
    if starts.dim() != 2 or starts.shape[1] != policy.num_params or starts.shape[0] < 1:
        raise ValueError(f"starts must be (B, {policy.num_params}) with B >= 1, got {tuple(starts.shape)}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    best_j = torch.full((starts.shape[0],), math.inf, dtype=starts.dtype)
    best_theta = starts.detach().clone()
    theta = starts.detach().clone().requires_grad_(True)
    opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe")
    evals = 0

    def closure() -> Tensor:
        nonlocal evals
        evals += 1
        opt.zero_grad()
        j = batched_total_cost(m0, s0, dynamics, policy, theta, horizon, cost, obs_noise_var)
        ok = torch.isfinite(j)
        big = torch.full_like(j, 1e10 * horizon)
        total = torch.where(ok, j, big).sum()
        total.backward()
        assert theta.grad is not None
        theta.grad[~ok] = 0.0
        theta.grad.nan_to_num_(0.0, 0.0, 0.0)
        jd = torch.where(ok, j.detach(), torch.full_like(best_j, math.inf))
        better = jd < best_j
        best_j[better] = jd[better]
        best_theta[better] = theta.detach()[better]
        return total.detach()

    # a linear-algebra failure in a line search ends the screen; what was found is kept
    with contextlib.suppress(RuntimeError):
        opt.step(closure)
    return ScreenResult(best_theta, best_j, evals)


class _Converged(Exception):
    """Raised inside the L-BFGS closure to end a restart whose ``J`` stopped improving."""


def optimise_policy(policy: Policy, dynamics: DynamicsModel, m0: Tensor, s0: Tensor, cost: ExpectedCost,
                    horizon: int, generator: torch.Generator | None = None, iterations: int = 50,
                    restarts: int = 1, perturb_scale: float = 0.1,
                    obs_noise_var: Tensor | None = None, rel_tol: float = 0.0,
                    patience: int = 10, candidates: Tensor | None = None, screen_iters: int = 10,
                    keep_start: bool = True) -> PolicyOptResult:
    """Minimise the predicted ``J(theta)`` with L-BFGS (strong Wolfe, autograd gradients).

    Without ``candidates``, restart 0 starts at the given parameters ``theta0``; restart ``r > 0`` at
    ``theta0 + perturb_scale * N(0, I)`` drawn from ``generator``. With ``candidates`` (e.g.
    :func:`fresh_starts`), ``theta0`` (unless ``keep_start`` is false) and the candidates are first
    screened together (:func:`screen_policies`, ``screen_iters`` iterations), and the restarts go on from
    the screened start with the best predicted ``J`` in place of ``theta0``. The best parameters seen in
    any evaluation are returned (``theta0`` itself counts only when ``keep_start``). A restart ends early
    when its best ``J`` improved by less than ``rel_tol * |J|`` over its last ``patience`` evaluations
    (relative convergence: L-BFGS's own tests are absolute and rarely fire on ``J``).

    Args:
        policy: initial policy (its flat vector is ``theta0``).
        dynamics, m0, s0, cost, horizon, obs_noise_var: see ``rollout_prediction``.
        generator: required when ``restarts > 1``.
        iterations: L-BFGS iteration budget per restart.
        restarts: number of optimisation runs.
        perturb_scale: std of the restart perturbation.
        rel_tol, patience: the relative-convergence stop (``rel_tol = 0``: off).
        candidates: optional ``(R, P)`` further starting parameters to screen.
        screen_iters: L-BFGS iterations of the screen.
        keep_start: screen (and keep as a fallback) ``theta0``; false re-initialises from the candidates.

    Returns:
        ``PolicyOptResult`` (``J_after <= J_before`` when ``keep_start``).
    """
    if restarts < 1 or iterations < 1:
        raise ValueError(f"restarts and iterations must be >= 1, got {restarts} and {iterations}")
    if restarts > 1 and generator is None:
        raise ValueError("a torch.Generator is required for restarts > 1")
    theta0 = policy.to_flat().detach().clone()
    if candidates is not None and (candidates.dim() != 2 or candidates.shape[1] != theta0.shape[0]
                                   or candidates.shape[0] < 1):
        raise ValueError(f"candidates must be (R, {theta0.shape[0]}) with R >= 1, got {tuple(candidates.shape)}")
    if candidates is None and not keep_start:
        raise ValueError("keep_start=False needs candidates to start from")

    def objective(theta: Tensor) -> Tensor:
        return rollout_prediction(m0, s0, dynamics, policy.with_flat(theta), horizon, cost, obs_noise_var).total

    with torch.no_grad():
        j0 = float(objective(theta0))
    best_j, best_theta = (j0, theta0) if math.isfinite(j0) and keep_start else (math.inf, theta0)
    evals, screen_j, chosen, origin = 0, [], -1, theta0
    if candidates is not None:
        starts = torch.cat([theta0[None], candidates.detach().to(theta0.dtype)]) if keep_start else candidates
        screen = screen_policies(policy, starts.detach().clone(), dynamics, m0, s0, cost, horizon, screen_iters,
                                 obs_noise_var)
        evals += screen.evaluations
        screen_j = [float(j) for j in screen.J]
        chosen = int(torch.argmin(screen.J))
        origin = screen.thetas[chosen].detach().clone()
        if screen_j[chosen] < best_j:
            best_j, best_theta = screen_j[chosen], origin
    restart_j: list[float] = []
    for r in range(restarts):
        start = origin if r == 0 else origin + perturb_scale * torch.randn(
            theta0.shape, generator=generator, dtype=theta0.dtype)
        theta = start.clone().requires_grad_(True)
        opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe")
        run_best = [math.inf]
        trace: list[float] = []  # this restart's best J after each evaluation

        def closure(theta: Tensor = theta, opt: torch.optim.LBFGS = opt, run_best: list[float] = run_best,
                    trace: list[float] = trace) -> Tensor:
            nonlocal best_j, best_theta, evals
            if rel_tol > 0 and len(trace) > patience and trace[-patience - 1] - trace[-1] < rel_tol * abs(trace[-1]):
                raise _Converged
            evals += 1
            opt.zero_grad()
            j = objective(theta)
            if not torch.isfinite(j):
                theta.grad = torch.zeros_like(theta)
                return torch.tensor(1e10 * horizon, dtype=theta.dtype)
            j.backward()
            jv = float(j.detach())
            run_best[0] = min(run_best[0], jv)
            trace.append(run_best[0])
            if jv < best_j:
                best_j, best_theta = jv, theta.detach().clone()
            return j.detach()

        # a linear-algebra failure deep in a line search ends this restart; what was found is kept
        with contextlib.suppress(RuntimeError, _Converged):
            opt.step(closure)
        restart_j.append(run_best[0])
    best = policy.with_flat(best_theta.detach())
    with torch.no_grad():
        pred = rollout_prediction(m0, s0, dynamics, best, horizon, cost, obs_noise_var).detach()
    return PolicyOptResult(best, j0, float(pred.total), pred, restart_j, evals, screen_j, chosen)


__all__ = ["PolicyOptResult", "RolloutPrediction", "ScreenResult", "fresh_starts", "optimise_policy", "propagate",
           "rollout_prediction", "screen_policies"]
