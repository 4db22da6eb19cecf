"""GP-MPC's receding-horizon controller: plan from the measured state, apply the first control, learn online.

Place in the loop: step 4, on the sim worker (:mod:`workers.sim.gpmpc` builds one per trial from the
trial's :class:`~schemas.gpmpc.GPMPCPolicySpec` and the model artifact). At every control step ``t`` of a
trial of ``T`` steps ``MPCController.act`` plans ``H_t`` controls from ``N(x, diag(obs_var))`` with
``solve.solve_mpc`` (the controller's one ``options.MPCOptions``, handed over intact). The horizon
(``horizon_mode``, :data:`HorizonMode`): ``"to_end"`` plans to the end of the trial, ``H_t = max(horizon,
T - t)`` (``horizon`` the floor); ``"fixed"`` plans ``horizon`` steps; ``"terminal"`` plans ``horizon``
steps and rolls on to the end of the trial with the guide's remaining controls held fixed, their expected
costs the terminal cost. Warm starts: at the first step the time-aligned guide (the learner's whole-trial
plan, ``guide[t : t + H_t]``), later the last plan shifted by one (``shift_plan``; when ``H_t`` did not
shrink, the step entering the horizon from the guide, else the last control) and, for the ``"sqp"``
solver, the last curvature matrix shifted alike (``sqp.shift_hessian``, shrinking with the horizon).
``observe`` conditions the GP on the new transition (``GPDynamics.condition``), so the model improves
within a trial without a refit.

Real-time iteration (``rti``, Diehl et al. 2005): after ``u_t`` is applied, ``prepare`` plans step
``t + 1`` from the predicted state (one-step prediction from ``x_t`` under ``u_t``, the measurement-noise
covariance) within the ``max_iters`` budget (and a wall-clock deadline when paced) and linearises the
result (``rti.linearise``); ``act`` at ``t + 1`` then only solves that QP for the measured deviation
(``rti.feedback``). A state that arrives late (past the deadline, or before the preparation was done)
gets the prepared plan's first control at once.
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal, get_args

import numpy as np
import torch

from workers.algorithms.gp.dynamics import build_training_data
from workers.algorithms.gp.predictor import DynamicsModel
from workers.algorithms.mpc.options import MPCOptions
from workers.algorithms.mpc.prediction import (
    DTYPE,
    ExpectedCost,
    LinearConstraint,
    MPCSolution,
    check_latent,
    lift_constraint,
    lift_cost,
    predict_controls,
)
from workers.algorithms.mpc.problem import check_bounds, numpy_plan
from workers.algorithms.mpc.rti import FeedbackQP, feedback, linearise
from workers.algorithms.mpc.solve import solve_mpc
from workers.algorithms.mpc.sqp import shift_hessian

Tensor = torch.Tensor
#: How ``shift_plan`` fills the last step of the warm start: the last control repeated, or zero.
Fill = Literal["last", "zero"]
#: How far a step plans: to the end of the trial (``horizon`` the floor), ``horizon`` steps, or ``horizon`` steps
#: and a terminal cost from the guide's tail (``MPCController``).
HorizonMode = Literal["to_end", "fixed", "terminal"]
HORIZON_MODES: tuple[HorizonMode, ...] = get_args(HorizonMode)
#: How :meth:`MPCController.act` got its control: a full solve, the RTI feedback QP, or the prepared plan (late).
ActPath = Literal["solve", "feedback", "late"]
#: The controller's options unless given: the ``"sqp"`` solver, 30 iterations a step, chance constraints.
CONTROLLER_OPTIONS = MPCOptions(max_iters=30, solver="sqp")


def shift_plan(controls: Tensor, fill: Fill = "last") -> Tensor:
    """Warm start for the next step: ``controls[1:]`` then the last control repeated (``"last"``) or zero."""
    if controls.dim() != 2 or controls.shape[0] < 1:
        raise ValueError(f"controls must be (H, U) with H >= 1, got {tuple(controls.shape)}")
    if fill not in ("last", "zero"):
        raise ValueError(f"fill must be 'last' or 'zero', got {fill!r}")
    tail = controls[-1:] if fill == "last" else torch.zeros_like(controls[-1:])
    return torch.cat([controls[1:], tail]).detach()


@dataclass(frozen=True, eq=False)
class Prepared:
    """What ``MPCController.prepare`` left for the step it prepared.

    Attributes:
        step: the control step it is for; m_pred: ``(S,)`` the predicted state mean it planned from (with a
            latent prior: of ``[x, h]``); solution: the SQP's plan from ``m_pred``; qp: the feedback QP at it
            (``None``: not built, e.g. the deadline passed or the torch backend); controls: the prepared plan
            (the QP's solution for ``dx = 0``; the SQP's plan without a QP); on_time: whether it was done
            before its deadline; ms: its compute time (prediction, SQP, linearisation, QP).
    """

    step: int
    m_pred: Tensor
    solution: MPCSolution
    qp: FeedbackQP | None
    controls: Tensor
    on_time: bool
    ms: float


class MPCController:
    """Receding-horizon controller: plan from the measured state, apply the first control, learn online.

    Args:
        dynamics: the model (``GPDynamics``; ``observe`` needs its ``condition``).
        angle_idx, cost, u_low, u_high, constraint: see ``solve.solve_mpc``.
        horizon: ``"fixed"`` and ``"terminal"``: the steps planned; ``"to_end"``: the fewest planned.
        options: the planner's options, handed to every solve as they are (default
            :data:`CONTROLLER_OPTIONS`: the ``"sqp"`` solver, ``max_iters`` 30 a step).
        condition_every: ``observe`` conditions the model once this many transitions are pending.
        fill: how ``shift_plan`` fills the last step of the warm start.
        warm_start: start each solve from the shifted last plan (``False``: from zero, for comparisons).
        jitter: initial state variance when ``act`` gets no ``obs_var``.
        carry_hessian: ``"sqp"`` with BFGS curvature: start each solve from the last step's matrix, shifted
            like the plan (``sqp.shift_hessian``), instead of ``objective_scale * I``.
        latent: meta-RL's latent prior ``(mean (L,), cov (L, L))`` of ``h`` (or ``None``; see :meth:`set_latent`).
        horizon_mode: :data:`HorizonMode`, ``"fixed"`` by default as in the schemas (chosen on the benchmark's
            tuning seeds, ``docs/gpmpc.md``); ``"to_end"`` and ``"terminal"`` need ``steps`` (without it they
            plan ``horizon`` steps; ``"terminal"`` without a :attr:`guide` has no tail).
        steps: ``T``, the trial's control steps (the rollout's step count), or ``None``.

    Latent dims (Saemundsson et al. 2018): with a latent prior the model's inputs are ``[phi(x_aug), u]`` of
    the augmented state ``x_aug = [x, h]`` (``S + L`` dims; ``angle_idx`` indexes ``x``) and it predicts the
    ``E = S`` differences of ``x``; ``h`` is a static state dim of the plan (``predict_controls``), so
    ``cov[x_t, h]`` is carried. ``cost`` and ``constraint`` stay on ``x``'s ``S`` dims: the controller lifts
    them (``lift_cost``, ``lift_constraint``), and the solution's prediction covers ``x_aug``.
    """

    def __init__(self, dynamics: DynamicsModel, angle_idx: Sequence[int], cost: ExpectedCost, horizon: int,
                 u_low: Tensor, u_high: Tensor, constraint: LinearConstraint | None = None,
                 options: MPCOptions = CONTROLLER_OPTIONS, condition_every: int = 1, fill: Fill = "last",
                 jitter: float = 1e-10, warm_start: bool = True, carry_hessian: bool = True,
                 latent: tuple[Tensor, Tensor] | None = None, horizon_mode: HorizonMode = "fixed",
                 steps: int | None = None) -> None:
        if horizon < 1 or condition_every < 1:
            raise ValueError(f"horizon and condition_every must be >= 1, got {horizon} and {condition_every}")
        if horizon_mode not in HORIZON_MODES:
            raise ValueError(f"horizon_mode must be one of {HORIZON_MODES}, got {horizon_mode!r}")
        if steps is not None and steps < 1:
            raise ValueError(f"steps must be >= 1 (or None), got {steps}")
        self.u_low, self.u_high = check_bounds(u_low, u_high)
        self.initial_dynamics = self.dynamics = dynamics
        self.angle_idx = tuple(int(a) for a in angle_idx)
        self.cost, self.horizon, self.constraint, self.options = cost, horizon, constraint, options
        self.horizon_mode, self.steps = horizon_mode, steps
        self.condition_every, self.fill, self.jitter = condition_every, fill, jitter
        self.warm_start, self.carry_hessian = warm_start, carry_hessian
        self.plan: Tensor | None = None
        #: The control step :attr:`plan` starts at (``None``: unknown, taken as the step before the next).
        self.plan_step: int | None = None
        #: A plan of the whole trial (``(T, U)``) the warm starts follow (see :meth:`act`), or ``None``.
        self.guide: Tensor | None = None
        self.hessian: np.ndarray | None = None
        #: The latest preparation (:meth:`prepare`), or ``None``; :attr:`last_path`: how :meth:`act` planned.
        self.prepared: Prepared | None = None
        self.last_path: ActPath = "solve"
        self._last: tuple[int, Tensor, Tensor, Tensor] | None = None  # (step, m0, s0, u) of the latest act
        self._lin_s = 0.0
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

    def horizon_at(self, step: int | None) -> int:
        """``H_t``: ``max(horizon, T - t)`` in ``"to_end"`` mode with ``T`` and ``t`` known, else ``horizon``."""
        if self.horizon_mode == "to_end" and self.steps is not None and step is not None:
            return max(self.horizon, self.steps - step)
        return self.horizon

    def tail_at(self, step: int | None, h: int) -> Tensor | None:
        """``"terminal"``: the guide's controls of steps ``t + H .. T - 1`` (held fixed), or ``None`` (none left)."""
        if self.horizon_mode != "terminal" or self.guide is None or step is None:
            return None
        end = self.steps if self.steps is not None else self.guide.shape[0]
        if step + h >= end:
            return None
        idx = torch.clamp(torch.arange(step + h, end), max=self.guide.shape[0] - 1)
        return self.guide[idx].clone()

    def _start(self, x: Tensor, obs_var: Tensor | None) -> tuple[Tensor, Tensor]:
        """``(m0, s0)`` of a plan from ``x`` (``(S,)``): ``N(x, diag(obs_var))``, with the latent prior appended."""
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
        if self.latent is not None:
            return torch.cat([x, self.latent[0]]), torch.block_diag(s0, self.latent[1])
        return x, s0

    def _warm(self, step: int | None, h: int) -> tuple[Tensor | None, np.ndarray | None]:
        """The warm start ``(H_t, U)`` of step ``step`` and the carried curvature ``(H_t U, H_t U)`` (or ``None``)."""
        window = self._guide_window(step, h)
        if self.plan is None or not self.warm_start:
            return window, None
        lag = 1 if step is None or self.plan_step is None else step - self.plan_step
        if lag not in (0, 1):
            return window, None
        rest = self.plan[lag:] if lag else self.plan
        if rest.shape[0] == 0:
            return window, None
        warm = rest[:h].clone()
        if warm.shape[0] < h:  # the step entering the horizon: the guide's at that time, else the last control
            fill = window[warm.shape[0]:] if window is not None else shift_plan(rest, self.fill)[-1:].expand(
                h - warm.shape[0], -1)
            warm = torch.cat([warm, fill])
        hess = None
        udim = self.u_low.shape[0]
        if self.hessian is not None and self.carry_hessian and lag == 1:
            hp = self.hessian.shape[0] // udim
            if hp == h:
                hess = shift_hessian(self.hessian, udim)
            elif hp == h + 1:
                hess = shift_hessian(self.hessian, udim, shrink=True)
        elif self.hessian is not None and self.carry_hessian and self.hessian.shape[0] == h * udim:
            hess = self.hessian
        return warm.detach(), hess

    def _solve(self, m0: Tensor, s0: Tensor, step: int | None, deadline: float | None = None) -> MPCSolution:
        cost, cons = self._problem(m0.shape[0] - (0 if self.latent is None else self.latent[0].shape[0]))
        h = self.horizon_at(step)
        warm, hess = self._warm(step, h)
        sol = solve_mpc(m0, s0, self.dynamics, self.angle_idx, cost, h, self.u_low, self.u_high, cons, self.options,
                        warm_start=warm, hessian=hess, tail=self.tail_at(step, h), deadline=deadline)
        self.plan, self.hessian, self.plan_step = sol.controls, sol.hessian, step
        return sol

    def act(self, x: Tensor, obs_var: Tensor | None = None, step: int | None = None,
            late: bool = False) -> tuple[Tensor, MPCSolution]:
        """Plan from ``N(x, diag(obs_var))`` (``x`` ``(S,)``) warm-started by the shifted last plan; return ``u_0``.

        With a :attr:`latent` prior ``N(mu_h, Sigma_h)`` the plan starts from ``m0 = [x, mu_h]``,
        ``s0 = blockdiag(diag(obs_var), Sigma_h)`` (``x`` and ``h`` independent), and the solution's
        prediction is of the augmented state ``[x, h]`` (``S + L`` dims).

        With a :attr:`guide` (a plan of the whole trial) and the control ``step``, the first solve starts
        from the guide's window at ``step`` and later warm starts take the step entering the horizon from
        the guide instead of repeating the last one.

        When :meth:`prepare` prepared this ``step``: the feedback of its QP on ``dx = x - m_pred``
        (:attr:`last_path` ``"feedback"``), or, when the state is ``late`` or the preparation was not done in
        time (no QP, or past its deadline), the prepared plan's first control at once (``"late"``); the
        solution returned is the prepared one with the plan replaced.
        """
        m0, s0 = self._start(x, obs_var)
        prep, self.prepared = self.prepared, None
        if prep is not None and step is not None and prep.step == step:
            if late or not prep.on_time or prep.qp is None:
                controls, self.last_path = prep.controls, "late"
            else:
                controls, self.last_path = feedback(prep.qp, (m0 - prep.m_pred)[:prep.qp.state_dim]), "feedback"
            self.plan, self.plan_step = controls, step
            self._last = (step, m0, s0, controls[0].clone())
            return controls[0].clone(), replace(prep.solution, controls=controls)
        self.last_path = "solve"
        sol = self._solve(m0, s0, step)
        self._last = (-1 if step is None else step, m0, s0, sol.controls[0].clone())
        return sol.controls[0].clone(), sol

    def prepare(self, obs_var: Tensor | None = None, deadline: float | None = None,
                start: Tensor | None = None) -> Prepared | None:
        """Real-time iteration's preparation of the next step (after :meth:`act` returned ``u_t``).

        Predicts the next state's mean (one moment-matched step from the last :meth:`act`'s start under
        ``u_t``; or ``start`` ``(S,)``, the start distribution's mean, to prepare step 0), plans from
        ``N(m_pred, diag(obs_var))`` with the usual warm start within ``options.max_iters`` (and, when a
        ``deadline`` is given, a ``time.perf_counter()`` time, no iteration starts after it less the expected
        linearisation time) and linearises at the plan (``rti.linearise``: the NumPy backend only; without it
        :meth:`act` returns the prepared plan's first control). Returns what it prepared (also
        :attr:`prepared`), or ``None`` when the trial has no next step.
        """
        t0 = time.perf_counter()
        if start is not None:
            step = 0
            m0, s0 = self._start(start, obs_var)
        elif self._last is not None:
            last, m_last, s_last, u = self._last
            step = last + 1
            if self.steps is not None and step >= self.steps:
                self.prepared = None
                return None
            _, s0 = self._start(m_last[:m_last.shape[0] - self._latent_dim()], obs_var)
            with torch.no_grad():
                pred = predict_controls(m_last, s_last, u.reshape(1, -1), self.dynamics, self.angle_idx)
            m0 = pred.means[1].detach().clone()
            if self.latent is not None:  # the latent mean may have been refined since the last act
                m0[-self.latent[0].shape[0]:] = self.latent[0]
        else:
            return None
        cut = None if deadline is None else deadline - 1.5 * self._lin_s
        sol = self._solve(m0, s0, step, cut)
        t1 = time.perf_counter()
        qp, controls = None, sol.controls
        if deadline is None or t1 < deadline:
            cost, cons = self._problem(m0.shape[0] - self._latent_dim())
            plan = numpy_plan(self.dynamics, cost, self.options.backend, self.angle_idx,
                              cons if self.options.mode != "none" else None, self.options.z,
                              self.tail_at(step, sol.controls.shape[0]))
            if plan is not None:
                qp = linearise(plan, m0, s0, sol.controls, self.u_low, self.u_high)
                if qp is not None:
                    controls = feedback(qp, np.zeros(qp.state_dim))
            self._lin_s = time.perf_counter() - t1
        t2 = time.perf_counter()
        on_time = deadline is None or t2 <= deadline
        self.prepared = Prepared(step, m0, sol, qp, controls, on_time, 1e3 * (t2 - t0))
        return self.prepared

    def _latent_dim(self) -> int:
        return 0 if self.latent is None else int(self.latent[0].shape[0])

    def _guide_window(self, step: int | None, h: int | None = None) -> Tensor | None:
        """The guide's controls for steps ``step .. step + H - 1`` (its last control repeated past its end)."""
        if self.guide is None or step is None:
            return None
        g = self.guide
        idx = torch.clamp(torch.arange(step, step + (self.horizon if h is None else h)), max=g.shape[0] - 1)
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
        """New trial: drop the warm start, preparation and pending transitions; restore the initial model unless
        ``keep_data``."""
        self.plan = self.hessian = None
        self.plan_step = self.prepared = self._last = None
        if keep_data:
            self.flush()
        else:
            self._pending = []
            self.dynamics = self.initial_dynamics


__all__ = ["CONTROLLER_OPTIONS", "HORIZON_MODES", "ActPath", "Fill", "HorizonMode", "MPCController", "Prepared",
           "shift_plan"]
