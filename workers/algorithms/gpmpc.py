"""GP-MPC: receding-horizon optimisation of control sequences through the GP dynamics model.

Place in the loop: where PILCO ships a policy, GP-MPC (Kamthe & Deisenroth, AISTATS 2018) ships the
model itself. At every control step the sim worker's ``MPCController.act`` plans ``u_0..u_{H-1}``
from ``N(x, diag(obs_var))`` with ``solve_mpc``, applies ``u_0``, and ``observe`` conditions the GP on
the new transition (``GPDynamics.condition``), so the model improves within a trial without a refit.

Planning. ``solve_mpc`` minimises ``J = sum_{t=1..H} E[c(x_t)]`` of the moment-matched prediction
(``gpmpc_model.predict_controls``) under ``u_low <= u_t <= u_high`` and the state constraints
``A x_t <= b`` ``(t = 1..H)`` in one of three modes: ``"chance"`` (``p(a^T x <= b) >= 1 - delta``:
``a^T mu + z sqrt(a^T Sigma a) <= b``, ``z = Phi^-1(1 - delta)``), ``"mean"`` (``z = 0``) or ``"none"``.
The solver works on controls scaled to ``[-1, 1]`` and returns the best point it evaluated. When no
feasible plan is found (after, for ``"sqp"``, its restoration steps, ``mpc_sqp.restore``) a phase-1
solve minimises ``sum relu(g)^2`` within the bounds; its plan is returned with ``feasible=False`` unless
it turns out feasible (then the constrained solve restarts from it).

Backends (``backend``). ``"numpy"`` (``mpc_numpy.rollout``, chosen by ``"auto"`` for a GPDynamics-like
model with a ``SaturatingCost``): one float64 forward pass carries the tangents of the means and
covariances in all ``H U`` controls, so ``J``, the margins, their whole Jacobian and a Gauss-Newton
curvature of ``J`` cost about 1.8 value-only passes. ``"torch"`` (the reference, and the only choice for
other dynamics or costs): one recorded forward pass and one batched reverse pass (autograd),
``active_band`` and ``jacobian`` steering the reverse passes.

Solvers (``solver``). The paper used SQP with BFGS updates; ``"slsqp"`` (scipy's) is that, and stays
``solve_mpc``'s default. It restarts its BFGS matrix from the identity at every call, so a receding
horizon relearns the curvature at every control step; its 3 iterations cost about 8 evaluations, all
with slopes, and its plans lag. ``"sqp"``
(``mpc_sqp.sqp``, ``MPCController``'s default) takes Gauss-Newton steps on the saturating cost (NumPy
backend; otherwise a damped BFGS matrix the controller carries to the next step, shifted with the plan),
solves each QP as a least-distance problem (one NNLS), backtracks on an l1 merit, and restores
feasibility by Gauss-Newton steps on the constraints, which nearly always spares the phase-1 solve.

Latent dims (meta-RL, Saemundsson et al. 2018). A model of ``E < S`` outputs leaves the trailing ``S - E``
state dims static (``predict_controls``): a latent configuration ``h ~ N(mu_h, Sigma_h)``, constant over the
horizon and a GP input, planned as the state ``[x, h]`` so that ``cov[x_t, h]`` is carried. ``MPCController``
takes the prior (``latent``, ``set_latent``) and lifts the caller's cost and constraint on ``x``.

Cost (one core, cart-pole sizes, M = 100 support points, H = 15, ``benchmarks/gpmpc_step_timing.py``):
the torch path pays eager dispatch, about 1 ms per horizon step for a forward pass and as much again
per Jacobian row. The NumPy pass takes about 0.35 ms per horizon step for values and 0.6 ms with the
slopes: the ``(pairs, M, M)`` matrix ``Q`` (its product, exponential and two products with it, bound by
memory traffic) is about half, NumPy's per-call overhead on the small arrays the rest. A control step
costs about ``jacobians * 9 ms + (evaluations - jacobians) * 5 ms`` plus 0.1 ms per QP: 3 SQP
iterations (about 3.5 slope passes and 1.5 value passes) take 40-45 ms there, 20-35 ms with M = 50 or
H = 10.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from scipy.optimize import minimize

from workers.algorithms.features import check_gaussian
from workers.algorithms.features import normalise_angle_idx as _angles
from workers.algorithms.gp_dynamics import build_training_data
from workers.algorithms.gpmpc_model import (
    DTYPE,
    ExpectedCost,
    LinearConstraint,
    MPCSolution,
    OpenLoopPrediction,
    chance_z,
    check_latent,
    constraint_margins,
    expected_costs,
    lift_constraint,
    lift_cost,
    predict_controls,
)
from workers.algorithms.gpmpc_problem import (
    BACKENDS,
    CURVATURES,
    MODES,
    SOLVERS,
    NumpyProblem,
    Problem,
    check_bounds,
    check_options,
    numpy_plan,
    shift_plan,
    torch_problem,
)
from workers.algorithms.mpc_sqp import restore, shift_hessian, sqp
from workers.algorithms.pilco import DynamicsModel

Tensor = torch.Tensor


def solve_mpc(m0: Tensor, s0: Tensor, dynamics: DynamicsModel, angle_idx: Sequence[int], cost: ExpectedCost,
              horizon: int, u_low: Tensor, u_high: Tensor, constraint: LinearConstraint | None = None,
              mode: str = "chance", delta: float = 0.05, warm_start: Tensor | None = None, max_iters: int = 100,
              tol: float = 1e-6, feas_tol: float = 1e-6, phase1_iters: int | None = None,
              active_band: float | None = None, jacobian: str = "auto", objective_scale: float = 1.0,
              backend: str = "auto", solver: str = "slsqp", hessian: np.ndarray | None = None,
              curvature: str = "auto") -> MPCSolution:
    """Optimise ``H`` deterministic controls from ``N(m0, s0)`` under bounds and state constraints.

    Args:
        m0: ``(S,)``; s0: ``(S, S)``; dynamics, angle_idx: see ``predict_controls`` (a model with ``E < S``
            outputs keeps the trailing ``S - E`` dims static, e.g. meta-RL's latent ``h`` in ``[x, h]``: then
            cost and constraint act on all ``S`` dims: ``lift_cost`` and ``lift_constraint`` lift those on ``x``).
        cost: any object with ``expected(m, s) -> scalar``; horizon: ``H >= 1``.
        u_low, u_high: ``(U,)`` control bounds (``u_low < u_high``).
        constraint: ``A x_t <= b`` for ``t = 1..H``, or ``None``.
        mode: ``"chance"`` (back-off ``z = Phi^-1(1 - delta)``), ``"mean"`` (``z = 0``) or ``"none"``.
        delta: violation probability per row and step in ``"chance"`` mode, in ``(0, 0.5]``.
        warm_start: ``(H, U)`` initial plan (clipped to the bounds); default ``clip(0)``.
        max_iters: iteration cap of the solver; tol: SLSQP's ``ftol`` / the SQP's predicted merit decrease
            at which it stops; feas_tol: largest margin counted feasible.
        phase1_iters: iteration cap of the phase-1 solve (default ``max_iters``).
        active_band: torch only: when given, only constraint rows with margin ``> -active_band`` get a
            gradient (the others enter the linearisation as constants; they get one again as soon as they
            come near). Rows active at the solution are always exact; this saves reverse passes.
        jacobian: torch only: ``"batched"`` (one vmapped reverse pass for all rows), ``"loop"`` (one
            reverse pass per row; less memory) or ``"auto"`` (batched unless ``rows * n_support^2`` is large).
        objective_scale: the initial curvature guess of ``J`` in controls scaled to ``[-1, 1]``: SLSQP
            minimises ``J / objective_scale`` (``ftol`` scaled alike) from an identity BFGS matrix; the SQP
            starts from ``objective_scale * I`` when no ``hessian`` is given.
        backend: ``"auto"`` (NumPy for a GPDynamics-like model with a ``SaturatingCost``, else torch),
            ``"numpy"`` (an error for other models or costs) or ``"torch"``.
        solver: ``"slsqp"`` or ``"sqp"`` (``mpc_sqp.sqp``).
        hessian: ``(HU, HU)`` positive definite initial BFGS matrix of the ``"sqp"`` solver (scaled controls).
        curvature: the ``"sqp"`` solver's model of the curvature: ``"bfgs"``, ``"gauss-newton"`` (NumPy
            backend only) or ``"auto"`` (Gauss-Newton where available); see ``mpc_sqp.sqp``.

    Returns:
        ``MPCSolution``; ``feasible=False`` with the least-violating plan found when no feasible one was.
    """
    check_gaussian(m0, s0, name="initial state")
    lo, hi = check_bounds(u_low, u_high)
    check_options(mode, backend, solver, jacobian, curvature)
    if horizon < 1 or max_iters < 1:
        raise ValueError(f"horizon and max_iters must be >= 1, got {horizon} and {max_iters}")
    if not objective_scale > 0:
        raise ValueError(f"objective_scale must be positive, got {objective_scale}")
    if constraint is not None and constraint.state_dim != m0.shape[0]:
        raise ValueError(f"constraint acts on S={constraint.state_dim} states, m0 has {m0.shape[0]}")
    if getattr(cost, "state_dim", m0.shape[0]) != m0.shape[0]:
        raise ValueError(f"cost acts on S={getattr(cost, 'state_dim', None)} states, m0 has {m0.shape[0]} "
                         "(lift a cost on x to [x, h] with lift_cost)")
    shape = (horizon, lo.shape[0])
    n_var = horizon * lo.shape[0]
    if warm_start is not None and tuple(warm_start.shape) != shape:
        raise ValueError(f"warm_start must be (H, U) = {shape}, got {tuple(warm_start.shape)}")
    if hessian is not None and np.shape(hessian) != (n_var, n_var):
        raise ValueError(f"hessian must be (HU, HU) = ({n_var}, {n_var}), got {np.shape(hessian)}")
    angles = _angles(angle_idx, m0.shape[0])
    cons = constraint if mode != "none" else None
    z = chance_z(delta) if mode == "chance" else 0.0
    m0, s0 = m0.detach().to(DTYPE), s0.detach().to(DTYPE)
    n_rows = 1 + (horizon * cons.n_rows if cons is not None else 0)
    mid, half = (0.5 * (hi + lo)).expand(shape), (0.5 * (hi - lo)).expand(shape)
    plan = numpy_plan(dynamics, cost, backend, angles, cons, z)
    if solver == "sqp" and curvature == "gauss-newton" and plan is None:
        raise ValueError("curvature='gauss-newton' needs the numpy backend (a GPDynamics-like model, a SaturatingCost)")
    prob: Problem
    if plan is not None:
        prob = NumpyProblem(plan, m0, s0, mid, half, feas_tol, n_rows, eager=solver == "slsqp")
    else:
        prob = torch_problem(m0, s0, dynamics, angles, cost, cons, z, mid, half, feas_tol, n_rows, jacobian)
    start = torch.zeros(shape, dtype=DTYPE) if warm_start is None else warm_start.detach().to(DTYPE)
    v0 = ((torch.minimum(torch.maximum(start, lo), hi) - mid) / half).reshape(-1).clamp(-1.0, 1.0).numpy()
    bounds = [(-1.0, 1.0)] * v0.shape[0]
    use_band = active_band is not None and plan is None
    final_hessian: list[np.ndarray | None] = [None if hessian is None else np.asarray(hessian, dtype=np.float64)]
    last_jacobian: list[np.ndarray | None] = [None]

    def rows_for(v: np.ndarray) -> np.ndarray | None:
        if not use_band:
            return None
        assert active_band is not None
        return np.concatenate([[0], 1 + np.flatnonzero(prob.values(v)[1:] > -active_band)])

    def constrained(v_start: np.ndarray) -> tuple[int, str]:
        if solver == "sqp":
            out = sqp(prob.evaluate, v_start, max_iters, tol, feas_tol, final_hessian[0], objective_scale, curvature)
            final_hessian[0], last_jacobian[0] = out.hessian, out.jacobian
            return out.iterations, out.message
        # SLSQP asks for slopes at the start and after every iteration; after the last one they only feed
        # its convergence test, so the Jacobian is skipped there (the previous slopes are handed back)
        asked: list[bytes] = []
        last = [np.zeros((n_rows, v0.shape[0]))]

        def slopes(v: np.ndarray) -> np.ndarray:
            key = v.tobytes()
            if key not in asked:
                asked.append(key)
            if len(asked) > max_iters:
                prob.values(v)
                return last[0]
            last[0] = prob.jacobian(v, rows_for(v))
            return last[0]

        ineq = [{"type": "ineq", "fun": lambda v: -prob.values(v)[1:], "jac": lambda v: -slopes(v)[1:]}]
        res: Any = minimize(lambda v: prob.values(v)[0] / objective_scale, v_start,
                            jac=lambda v: slopes(v)[0] / objective_scale, method="SLSQP", bounds=bounds,
                            constraints=ineq if cons is not None else (),
                            options={"maxiter": max_iters, "ftol": tol / objective_scale})
        return int(res.nit), str(res.message)

    name = "SQP" if solver == "sqp" else "SLSQP"
    iters, msg = constrained(v0)
    status, ran_phase1 = f"{name}: {msg}", False
    if (solver == "sqp" and cons is not None and prob.best is not None and prob.best[0][0] == 1
            and final_hessian[0] is not None):  # a few Gauss-Newton steps on the constraints before phase 1
        ran_phase1 = True
        steps, ok = restore(prob.evaluate, prob.best[1], final_hessian[0], phase1_iters or max_iters, feas_tol,
                            last_jacobian[0])
        iters += steps
        status += f"; restoration: {'feasible' if ok else 'infeasible'} after {steps} steps"
    if cons is not None and (prob.best is None or prob.best[0][0] == 1):
        ran_phase1 = True
        if isinstance(prob, NumpyProblem):
            prob.eager = True  # L-BFGS-B wants the slopes at every point it evaluates

        def violation(v: np.ndarray) -> tuple[float, np.ndarray]:  # aims 10 feas_tol inside, to land feasible
            g = np.maximum(prob.values(v)[1:] + 10.0 * feas_tol, 0.0)
            jac = prob.jacobian(v, 1 + np.flatnonzero(g > 0.0))[1:]
            return float(g @ g), 2.0 * g @ jac

        p1 = minimize(violation, v0 if prob.best is None else prob.best[1], jac=True, method="L-BFGS-B",
                      bounds=bounds, options={"maxiter": phase1_iters or max_iters, "ftol": 1e-15, "gtol": 1e-12})
        iters += int(p1.nit)
        status += f"; phase-1 L-BFGS-B: {p1.message}"
        if prob.best is not None and prob.best[0][0] == 0:  # phase 1 found a feasible plan: optimise from it
            more, msg = constrained(prob.best[1])
            iters += more
            status += f"; {name} from the feasible plan: {msg}"
    if prob.best is None:  # every evaluation was non-finite: return the (clipped) start, flagged by its margins
        u = prob.controls(v0)
        pred, g = prob.predict(u)
    else:
        u_eval = prob.controls(prob.best[1])
        u = torch.minimum(torch.maximum(u_eval, lo), hi)
        pred, g = prob.prediction(prob.best[2])
        if not torch.equal(u, u_eval):
            pred, g = prob.predict(u)
    worst = float(g.max()) if g.numel() else -math.inf
    viol = max(0.0, worst) if math.isfinite(worst) else (0.0 if worst == -math.inf else math.inf)
    return MPCSolution(u.detach(), pred, float(pred.total), g, bool(worst <= feas_tol), viol, iters,
                       prob.evaluations, prob.jacobians, ran_phase1, status, "numpy" if plan is not None else "torch",
                       final_hessian[0] if solver == "sqp" else None)


class MPCController:
    """Receding-horizon controller: plan from the measured state, apply the first control, learn online.

    Args:
        dynamics: the model (``GPDynamics``; ``observe`` needs its ``condition``).
        angle_idx, cost, horizon, u_low, u_high, constraint, mode, delta, max_iters, tol, active_band,
            jacobian, objective_scale, backend, solver, curvature: see ``solve_mpc`` (``max_iters`` caps the
            SQP iterations per step; the solver defaults to ``"sqp"`` here).
        condition_every: ``observe`` conditions the model once this many transitions are pending.
        fill: how ``shift_plan`` fills the last step of the warm start.
        warm_start: start each solve from the shifted last plan (``False``: from zero, for comparisons).
        jitter: initial state variance when ``act`` gets no ``obs_var``.
        carry_hessian: ``"sqp"`` with BFGS curvature: start each solve from the last step's matrix, shifted
            like the plan (``mpc_sqp.shift_hessian``), instead of ``objective_scale * I``.
        latent: meta-RL's latent prior ``(mean (L,), cov (L, L))`` of ``h`` (or ``None``; see :meth:`set_latent`).

    Latent dims (Saemundsson et al. 2018): with a latent prior the model's inputs are ``[phi(x_aug), u]`` of
    the augmented state ``x_aug = [x, h]`` (``S + L`` dims; ``angle_idx`` indexes ``x``) and it predicts the
    ``E = S`` differences of ``x``; ``h`` is a static state dim of the plan (``predict_controls``), so
    ``cov[x_t, h]`` is carried. ``cost`` and ``constraint`` stay on ``x``'s ``S`` dims: the controller lifts
    them (``lift_cost``, ``lift_constraint``), and the solution's prediction covers ``x_aug``.
    """

    def __init__(self, dynamics: DynamicsModel, angle_idx: Sequence[int], cost: ExpectedCost, horizon: int,
                 u_low: Tensor, u_high: Tensor, constraint: LinearConstraint | None = None, mode: str = "chance",
                 delta: float = 0.05, max_iters: int = 30, tol: float = 1e-6, condition_every: int = 1,
                 fill: str = "last", jitter: float = 1e-10, active_band: float | None = None,
                 jacobian: str = "auto", warm_start: bool = True, objective_scale: float = 1.0,
                 backend: str = "auto", solver: str = "sqp", carry_hessian: bool = True,
                 curvature: str = "auto", latent: tuple[Tensor, Tensor] | None = None) -> None:
        check_options(mode, backend, solver, jacobian, curvature)
        if horizon < 1 or max_iters < 1 or condition_every < 1:
            raise ValueError(f"horizon, max_iters and condition_every must be >= 1, "
                             f"got {horizon}, {max_iters} and {condition_every}")
        if mode == "chance":
            chance_z(delta)
        self.u_low, self.u_high = check_bounds(u_low, u_high)
        self.initial_dynamics = self.dynamics = dynamics
        self.angle_idx = tuple(int(a) for a in angle_idx)
        self.cost, self.horizon, self.constraint, self.mode, self.delta = cost, horizon, constraint, mode, delta
        self.max_iters, self.tol, self.condition_every, self.fill, self.jitter = (
            max_iters, tol, condition_every, fill, jitter)
        self.active_band, self.jacobian, self.warm_start = active_band, jacobian, warm_start
        self.objective_scale, self.backend, self.solver, self.carry_hessian, self.curvature = (
            objective_scale, backend, solver, carry_hessian, curvature)
        self.plan: Tensor | None = None
        #: A plan of the whole trial (``(T, U)``) the warm starts follow (see :meth:`act`), or ``None``.
        self.guide: Tensor | None = None
        self.hessian: np.ndarray | None = None
        self._pending: list[tuple[Tensor, Tensor]] = []
        #: The latent prior ``(mean (L,), cov (L, L))`` plans start from, or ``None`` (no latent dims).
        self.latent: tuple[Tensor, Tensor] | None = None
        self._lifted: tuple[tuple[int, int], ExpectedCost, LinearConstraint | None] | None = None
        if latent is not None:
            self.set_latent(*latent)

    def set_latent(self, mean: Tensor, cov: Tensor) -> None:
        """Plan from the latent prior ``h ~ N(mean, cov)`` (``(L,)``, ``(L, L)``) from the next :meth:`act` on."""
        self.latent = check_latent(mean, cov)

    def _problem(self, sdim: int) -> tuple[ExpectedCost, LinearConstraint | None]:
        """The cost and constraint on the planned state: the caller's, lifted to ``S + L`` dims with a latent."""
        if self.latent is None:
            return self.cost, self.constraint
        key = (sdim, self.latent[0].shape[0])
        if self._lifted is None or self._lifted[0] != key:
            if self.constraint is not None and self.constraint.state_dim != sdim:
                raise ValueError(f"constraint acts on S={self.constraint.state_dim} states, x has {sdim}")
            cons = None if self.constraint is None else lift_constraint(self.constraint, key[1])
            self._lifted = (key, lift_cost(self.cost, key[1], sdim), cons)
        return self._lifted[1], self._lifted[2]

    def act(self, x: Tensor, obs_var: Tensor | None = None, step: int | None = None) -> tuple[Tensor, MPCSolution]:
        """Plan from ``N(x, diag(obs_var))`` (``x`` ``(S,)``) warm-started by the shifted last plan; return ``u_0``.

        With a :attr:`latent` prior ``N(mu_h, Sigma_h)`` the plan starts from ``m0 = [x, mu_h]``,
        ``s0 = blockdiag(diag(obs_var), Sigma_h)`` (``x`` and ``h`` independent), and the solution's
        prediction is of the augmented state ``[x, h]`` (``S + L`` dims).

        With a :attr:`guide` (a plan of the whole trial) and the control ``step``, the first solve starts
        from the guide's window at ``step`` and later warm starts take the step entering the horizon from
        the guide instead of repeating the last one.
        """
        if x.dim() != 1:
            raise ValueError(f"x must be a state (S,), got {tuple(x.shape)}")
        x = x.detach().to(DTYPE)
        sdim = x.shape[0]
        if obs_var is None:
            s0 = self.jitter * torch.eye(sdim, dtype=DTYPE)
        elif obs_var.shape != (sdim,) or not bool((obs_var >= 0).all()):
            raise ValueError(f"obs_var must be ({sdim},) and non-negative, got {tuple(obs_var.shape)}")
        else:
            s0 = torch.diag(obs_var.detach().to(DTYPE))
        cost, cons = self._problem(sdim)
        if self.latent is not None:
            x, s0 = torch.cat([x, self.latent[0]]), torch.block_diag(s0, self.latent[1])
        warm = None if self.plan is None or not self.warm_start else shift_plan(self.plan, self.fill)
        window = self._guide_window(step)
        if window is not None:
            if warm is None:
                warm = window
            else:
                warm[-1] = window[-1]
        hess = None
        if self.hessian is not None and self.carry_hessian and self.warm_start:
            hess = shift_hessian(self.hessian, self.u_low.shape[0])
        sol = solve_mpc(x, s0, self.dynamics, self.angle_idx, cost, self.horizon, self.u_low, self.u_high,
                        cons, self.mode, self.delta, warm, self.max_iters, self.tol,
                        active_band=self.active_band, jacobian=self.jacobian, objective_scale=self.objective_scale,
                        backend=self.backend, solver=self.solver, hessian=hess, curvature=self.curvature)
        self.plan, self.hessian = sol.controls, sol.hessian
        return sol.controls[0].clone(), sol

    def _guide_window(self, step: int | None) -> Tensor | None:
        """The guide's controls for steps ``step .. step + H - 1`` (its last control repeated past its end)."""
        if self.guide is None or step is None:
            return None
        g = self.guide
        idx = torch.clamp(torch.arange(step, step + self.horizon), max=g.shape[0] - 1)
        return g[idx].clone()

    def observe(self, x: Tensor, u: Tensor, x_next: Tensor) -> None:
        """Record the transition ``(x, u) -> x_next``; condition the model every ``condition_every`` calls.

        With a latent prior the model input is that of ``[x, mu_h]`` (the latent mean stands in for ``h``)
        and the targets are the model's ``E`` differences of ``x``. A model without ``condition`` (e.g. a
        sparse variational GP, which its learner updates) then records nothing, silently; without a latent
        prior such a model is an error (``TypeError``) at the conditioning.
        """
        if self.latent is not None and getattr(self.dynamics, "condition", None) is None:
            return
        xs = torch.stack([x, x_next]).to(DTYPE)
        if self.latent is not None:
            xs = torch.cat([xs, self.latent[0].expand(2, -1)], 1)
        inp, tgt = build_training_data(xs, u.reshape(1, -1).to(DTYPE), self.angle_idx)
        e = getattr(self.dynamics, "output_dim", None)
        self._pending.append((inp, tgt if e is None else tgt[:, :e]))
        if len(self._pending) >= self.condition_every:
            self.flush()

    def flush(self) -> None:
        """Condition the model on all pending transitions now."""
        if not self._pending:
            return
        condition = getattr(self.dynamics, "condition", None)
        if condition is None:
            raise TypeError(f"{type(self.dynamics).__name__} has no condition(new_inputs, new_targets)")
        inp = torch.cat([p[0] for p in self._pending])
        tgt = torch.cat([p[1] for p in self._pending])
        self._pending = []
        self.dynamics = condition(inp, tgt)

    @property
    def pending(self) -> int:
        """Transitions observed but not yet conditioned on."""
        return len(self._pending)

    def reset(self, keep_data: bool = False) -> None:
        """New trial: drop the warm start and pending transitions; restore the initial model unless ``keep_data``."""
        self.plan = self.hessian = None
        if keep_data:
            self.flush()
        else:
            self._pending = []
            self.dynamics = self.initial_dynamics


__all__ = ["BACKENDS", "CURVATURES", "MODES", "SOLVERS", "ExpectedCost", "LinearConstraint", "MPCController",
           "MPCSolution", "OpenLoopPrediction", "chance_z", "constraint_margins", "expected_costs", "lift_constraint",
           "lift_cost", "predict_controls", "shift_plan", "solve_mpc"]
