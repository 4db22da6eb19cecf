"""Policy kind ``gpmpc``: GP-MPC planning at every control step on the sim worker (step 4 of the loop).

:mod:`workers.sim.policies` registers :func:`build_gpmpc_policy` (imported on first use: torch and the
planner load only for GP-MPC trials). A
:class:`~schemas.gpmpc.GPMPCPolicySpec` names the model artifact the learner stored (by iteration and
sha256); the worker fetches its bytes before the trial (``workers.sim.service.ModelCache``) and hands them
over in the
:class:`~workers.sim.policies.PolicyContext`. The factory checks them against the reference and the
robot (:func:`workers.model_artifacts.model_from_bytes`; a bad artifact is a :class:`SpecError`, which
fails the trial with the reason) and builds a :class:`~workers.algorithms.gpmpc.MPCController` on the
robot's saturating cost (:mod:`workers.robot_models`, the same cost the learner uses) under the
spec's state constraints (the wall).

Each :meth:`GPMPCPolicy.act` first conditions the GP on the transition the previous action caused
(no refit of the hyperparameters), then plans from the measured state (the measurement noise as the
initial covariance) warm-started from the shifted previous plan, and reports the step
(:meth:`GPMPCPolicy.step_info`: planning time, expected cost, feasibility, the planned tube), which the
rollout records in the trial file and the monitoring draws.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from robots.base import Robot
from schemas.errors import SpecError
from schemas.gpmpc import GPMPCPolicySpec
from workers.algorithms.gpmpc import MPCController
from workers.model_artifacts import model_from_bytes
from workers.robot_models import planning_constraint, robot_model
from workers.sim.policies import PolicyContext, StepInfo

DTYPE = torch.float64
#: The policy kind this module registers.
KIND = "gpmpc"


class GPMPCPolicy:
    """A GP-MPC controller driven through numpy states (one trial).

    Args:
        controller: The planner on the trial's model.
        obs_var: ``(S,)`` measurement-noise variance of the observed state (``None``: noise-free).
    """

    def __init__(self, controller: MPCController, obs_var: torch.Tensor | None) -> None:
        self.controller = controller
        self.obs_var = obs_var
        self._prev: tuple[torch.Tensor, torch.Tensor] | None = None
        self._info: StepInfo | None = None

    def act(self, state: np.ndarray, t: int) -> np.ndarray:
        """Condition on the last transition, plan from ``state``, return the plan's first control."""
        x = torch.as_tensor(np.asarray(state, dtype=np.float64))
        t0 = time.perf_counter()
        if self._prev is not None and t > 0:
            self.controller.observe(self._prev[0], self._prev[1], x)
        t1 = time.perf_counter()
        u, sol = self.controller.act(x, self.obs_var, step=t)
        t2 = time.perf_counter()
        self._prev = (x, u)
        pred = sol.prediction
        stds = torch.diagonal(pred.covs, dim1=-2, dim2=-1).clamp_min(0.0).sqrt()
        scalars = {"plan_ms": 1e3 * (t2 - t1), "condition_ms": 1e3 * (t1 - t0),
                   "expected_cost": sol.expected_cost, "feasible": float(sol.feasible),
                   "max_violation": sol.max_violation, "iterations": float(sol.iterations),
                   "evaluations": float(sol.evaluations), "phase1": float(sol.phase1)}
        self._info = StepInfo({k: v for k, v in scalars.items() if math.isfinite(v)},
                              pred.means.numpy().copy(), stds.numpy().copy())
        out: np.ndarray = u.numpy().astype(np.float64, copy=True)
        return out

    def step_info(self) -> StepInfo | None:
        """What the latest :meth:`act` did."""
        return self._info


def build_gpmpc_policy(spec: Any, robot: Robot, rng: np.random.Generator, context: PolicyContext) -> GPMPCPolicy:
    """The factory of policy kind ``gpmpc``.

    Raises:
        SpecError: no model bytes were resolved, they are not the named artifact or not a model of this
            robot, or the spec does not fit the robot.
    """
    if not isinstance(spec, GPMPCPolicySpec):
        spec = GPMPCPolicySpec.model_validate(dict(spec))
    if context.model is None:
        raise SpecError("a gpmpc trial needs its model artifact, and none was fetched")
    art = model_from_bytes(context.model, spec.model)
    if art.state_dim != robot.state_dim or art.angle_idx != tuple(robot.angle_indices):
        raise SpecError(f"the model is of {art.state_dim} states with angles {list(art.angle_idx)}; {robot.name} has "
                        f"{robot.state_dim} with angles {list(robot.angle_indices)}")
    if art.dynamics.input_dim != robot.state_dim + len(robot.angle_indices) + robot.action_dim:
        raise SpecError(f"the model takes {art.dynamics.input_dim} inputs; {robot.name} needs "
                        f"{robot.state_dim + len(robot.angle_indices) + robot.action_dim}")
    try:
        model = robot_model(robot.name, "gpmpc")
    except KeyError as e:
        raise SpecError(str(e.args[0])) from None
    cost = model.cost(robot, spec.cost_width)
    rows = planning_constraint(spec.constraints if spec.mode != "none" else [], robot.state_dim)
    controller = MPCController(
        art.dynamics, robot.angle_indices, cost, spec.horizon, torch.as_tensor(robot.action_low, dtype=DTYPE),
        torch.as_tensor(robot.action_high, dtype=DTYPE), rows, spec.mode,
        spec.delta, spec.max_iters, condition_every=spec.condition_every)
    if spec.guide is not None:
        guide = torch.tensor(spec.guide, dtype=DTYPE)
        if guide.shape[1] != robot.action_dim:
            raise SpecError(f"the guide has {guide.shape[1]} controls per step; {robot.name} has {robot.action_dim}")
        controller.guide = torch.minimum(torch.maximum(guide, controller.u_low), controller.u_high)
    noise = robot.noise_std
    obs_var = torch.full((robot.state_dim,), noise**2, dtype=DTYPE) if noise > 0 else None
    return GPMPCPolicy(controller, obs_var)
