"""GP-MPC's receding-horizon controller: plan from the measured state, apply the first control, learn online.

Place in the loop: step 4, on the sim worker (:mod:`workers.sim.gpmpc` builds one per trial from the
trial's :class:`~schemas.gpmpc.GPMPCPolicySpec` and the model artifact). At every control step
``MPCController.act`` plans ``u_0..u_{H-1}`` from ``N(x, diag(obs_var))`` with ``solve.solve_mpc`` (the
controller's one ``options.MPCOptions``, handed over intact), warm-started from the shifted last plan
(``shift_plan``) and, for the ``"sqp"`` solver, the shifted last curvature matrix (``sqp.shift_hessian``);
``observe`` conditions the GP on the new transition (``GPDynamics.condition``), so the model improves
within a trial without a refit.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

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
)
from workers.algorithms.mpc.problem import check_bounds
from workers.algorithms.mpc.solve import solve_mpc
from workers.algorithms.mpc.sqp import shift_hessian

Tensor = torch.Tensor
#: How ``shift_plan`` fills the last step of the warm start: the last control repeated, or zero.
Fill = Literal["last", "zero"]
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


class MPCController:
    """Receding-horizon controller: plan from the measured state, apply the first control, learn online.

    Args:
        dynamics: the model (``GPDynamics``; ``observe`` needs its ``condition``).
        angle_idx, cost, horizon, u_low, u_high, constraint: see ``solve.solve_mpc``.
        options: the planner's options, handed to every solve as they are (default
            :data:`CONTROLLER_OPTIONS`: the ``"sqp"`` solver, ``max_iters`` 30 a step).
        condition_every: ``observe`` conditions the model once this many transitions are pending.
        fill: how ``shift_plan`` fills the last step of the warm start.
        warm_start: start each solve from the shifted last plan (``False``: from zero, for comparisons).
        jitter: initial state variance when ``act`` gets no ``obs_var``.
        carry_hessian: ``"sqp"`` with BFGS curvature: start each solve from the last step's matrix, shifted
            like the plan (``sqp.shift_hessian``), instead of ``objective_scale * I``.
        latent: meta-RL's latent prior ``(mean (L,), cov (L, L))`` of ``h`` (or ``None``; see :meth:`set_latent`).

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
                 latent: tuple[Tensor, Tensor] | None = None) -> None:
        if horizon < 1 or condition_every < 1:
            raise ValueError(f"horizon and condition_every must be >= 1, got {horizon} and {condition_every}")
        self.u_low, self.u_high = check_bounds(u_low, u_high)
        self.initial_dynamics = self.dynamics = dynamics
        self.angle_idx = tuple(int(a) for a in angle_idx)
        self.cost, self.horizon, self.constraint, self.options = cost, horizon, constraint, options
        self.condition_every, self.fill, self.jitter = condition_every, fill, jitter
        self.warm_start, self.carry_hessian = warm_start, carry_hessian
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
        sol = solve_mpc(x, s0, self.dynamics, self.angle_idx, cost, self.horizon, self.u_low, self.u_high, cons,
                        self.options, warm_start=warm, hessian=hess)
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


__all__ = ["CONTROLLER_OPTIONS", "Fill", "MPCController", "shift_plan"]
