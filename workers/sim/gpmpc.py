"""Policy kind ``gpmpc``: GP-MPC planning at every control step on the sim worker (step 4 of the loop).

:mod:`workers.sim.policies` registers :func:`build_gpmpc_policy` (imported on first use: torch and the
planner load only for GP-MPC trials). A
:class:`~schemas.gpmpc.GPMPCPolicySpec` names the model artifact the learner stored (by iteration and
sha256); the worker fetches its bytes before the trial (``workers.sim.service.ModelCache``) and hands them
over in the
:class:`~workers.sim.policies.PolicyContext`. The factory checks them against the reference and the
robot (:func:`workers.model_artifacts.model_from_bytes`; a bad artifact is a :class:`SpecError`, which
fails the trial with the reason) and builds a :class:`~workers.algorithms.mpc.controller.MPCController` on the
robot's saturating cost (from its card by :mod:`workers.robot_models`, the same cost the learner uses) under
the spec's state constraints (the wall), with the spec's planner options (:func:`planner_options`: the
``Literal`` mode passed intact, as one :class:`~workers.algorithms.mpc.options.MPCOptions`, to every solve).

Each :meth:`GPMPCPolicy.act` first conditions the GP on the transition the previous action caused
(no refit of the hyperparameters; a meta-RL model instead refines its belief ``q(h)`` about the
configuration's latent every ``latent.update_every`` steps from the trial's transitions so far, with the
shared GP fixed: :func:`workers.algorithms.meta.lvgp.infer_latent`), then plans from the measured state (the
measurement noise as the initial covariance) warm-started from the shifted previous plan, and reports the step
(:meth:`GPMPCPolicy.step_info`: planning time, expected cost, feasibility, the planned tube), which the
rollout records in the trial file and the monitoring draws. The controller plans ``spec.horizon_mode``'s
horizon over the trial's ``T = robot.steps`` control steps. With ``spec.rti`` (real-time iteration) the
rollout calls :meth:`GPMPCPolicy.prepare` once before the trial (step 0 prepared from the start
distribution's mean, from the robot card) and after every step: the conditioning on the last transition
and the next step's SQP iterations run there, in the control period, and :meth:`GPMPCPolicy.act` only solves
the prepared QP for the measured state. Step scalars: ``latency_ms`` (state in to control out),
``compute_ms`` (that step's planning compute: the feedback plus the preparation it used, or the whole solve),
``prepare_ms``, ``plan_ms`` (the controller's time in ``act``: the feedback QP under RTI, else the solve),
``condition_ms`` and ``latent_ms`` (under RTI: those of the preparation the step used, so a belief update
after transition ``k`` shows at step ``k + 1``), ``horizon`` (steps planned), ``rti`` (1: the feedback QP
gave the control), ``late`` (1: the prepared plan's first control, the preparation having missed its deadline).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from robots.base import Robot
from schemas.errors import SpecError
from schemas.gpmpc import GPMPCPolicySpec
from workers.algorithms.gp.features import feature_index, trig_augment
from workers.algorithms.gp.sparse_dynamics import SparseGPDynamics
from workers.algorithms.meta.lvgp import infer_latent
from workers.algorithms.mpc import CONTROLLER_OPTIONS, MPCController, MPCOptions
from workers.model_artifacts import LatentLayout, model_from_bytes
from workers.robot_models import initial, model_problem, planning_constraint, planning_cost
from workers.sim.policies import PolicyContext, StepInfo

DTYPE = torch.float64
#: The policy kind this module registers.
KIND = "gpmpc"


class GPMPCPolicy:
    """A GP-MPC controller driven through numpy states (one trial).

    Args:
        controller: The planner on the trial's model.
        obs_var: ``(S,)`` measurement-noise variance of the observed state (``None``: noise-free).
        latent: meta-RL's online belief about the configuration (``None``: none).
        rti: real-time iteration: :meth:`prepare` (the rollout calls it after each step, and once before
            the trial) prepares the next step's QP, and :meth:`act` only solves it.
        start: ``(S,)`` the start distribution's mean, from which :meth:`prepare` prepares step 0.
    """

    def __init__(self, controller: MPCController, obs_var: torch.Tensor | None,
                 latent: OnlineLatent | None = None, rti: bool = False, start: torch.Tensor | None = None) -> None:
        self.controller = controller
        self.obs_var = obs_var
        self.latent = latent
        self.rti, self.start = rti, start
        self._prev: tuple[torch.Tensor, torch.Tensor] | None = None
        #: RTI: the transition ``(x, u, x_next)`` that waits for the next prepare()
        self._unobserved: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self._prepare_ms = math.nan
        self._prepared_absorb = (math.nan, math.nan)  # (condition_ms, latent_ms) of the latest preparation
        self._info: StepInfo | None = None

    def _absorb(self, prev: tuple[torch.Tensor, torch.Tensor] | None, x: torch.Tensor) -> tuple[float, float]:
        """Condition on the transition ``prev = (x_prev, u_prev) -> x`` (or refine the latent belief); its
        ``(condition_ms, latent_ms)``."""
        t0 = time.perf_counter()
        latent_ms = math.nan
        if prev is not None:
            if self.latent is None:
                self.controller.observe(prev[0], prev[1], x)
            elif self.latent.add(prev[0], prev[1], x):
                mean, var = self.latent.infer()
                self.controller.set_latent(mean, torch.diag(var))
                latent_ms = 1e3 * (time.perf_counter() - t0)
        return 1e3 * (time.perf_counter() - t0), latent_ms

    def act(self, state: np.ndarray, t: int) -> np.ndarray:
        """Condition on the last transition, plan from ``state``, return the plan's first control.

        With a preparation of step ``t`` (real-time iteration) only the prepared QP is solved here and the
        conditioning waits for the next :meth:`prepare`.
        """
        x = torch.as_tensor(np.asarray(state, dtype=np.float64))
        t0 = time.perf_counter()
        prep = self.controller.prepared
        fast = self.rti and prep is not None and prep.step == t
        condition_ms, latent_ms = math.nan, math.nan
        if t == 0:
            self._prev = None
        if fast:  # the transition into x is conditioned on in the next prepare(); report the last one's
            self._unobserved = None if self._prev is None else (*self._prev, x)
            condition_ms, latent_ms = self._prepared_absorb
        else:
            condition_ms, latent_ms = self._absorb(self._prev, x)
        t1 = time.perf_counter()
        u, sol = self.controller.act(x, self.obs_var, step=t)
        t2 = time.perf_counter()
        self._prev = (x, u)
        path = self.controller.last_path
        pred, sdim = sol.prediction, x.shape[0]  # a meta-RL plan's state carries h after the robot's state
        stds = torch.diagonal(pred.covs, dim1=-2, dim2=-1)[:, :sdim].clamp_min(0.0).sqrt()
        compute = 1e3 * (t2 - t0) + (self._prepare_ms if fast and math.isfinite(self._prepare_ms) else 0.0)
        scalars = {"plan_ms": 1e3 * (t2 - t1), "condition_ms": condition_ms, "latency_ms": 1e3 * (t2 - t0),
                   "compute_ms": compute, "prepare_ms": self._prepare_ms if fast else math.nan,
                   "horizon": float(sol.controls.shape[0]), "rti": float(path == "feedback"),
                   "late": float(path == "late"),
                   "expected_cost": sol.expected_cost, "feasible": float(sol.feasible),
                   "max_violation": sol.max_violation, "iterations": float(sol.iterations),
                   "evaluations": float(sol.evaluations), "phase1": float(sol.phase1), "latent_ms": latent_ms}
        if self.latent is not None:
            scalars.update(self.latent.scalars())
        self._info = StepInfo({k: v for k, v in scalars.items() if math.isfinite(v)},
                              pred.means[:, :sdim].numpy().copy(), stds.numpy().copy())
        out: np.ndarray = u.numpy().astype(np.float64, copy=True)
        return out

    def prepare(self, deadline: float | None = None) -> None:
        """Real-time iteration's preparation of the next step (no-op without ``rti``): condition on the last
        transition, then ``MPCController.prepare`` from the predicted next state (before the trial: from
        :attr:`start`), within ``max_iters`` and, when paced, the ``time.perf_counter()`` ``deadline``."""
        if not self.rti:
            return
        t0 = time.perf_counter()
        self._prepared_absorb = (math.nan, math.nan)
        if self._unobserved is not None:
            x_prev, u_prev, x = self._unobserved
            self._prepared_absorb = self._absorb((x_prev, u_prev), x)
            self._unobserved = None
        if self._prev is None:
            if self.start is None:
                return
            self.controller.prepare(self.obs_var, deadline, start=self.start)
        else:
            self.controller.prepare(self.obs_var, deadline)
        self._prepare_ms = 1e3 * (time.perf_counter() - t0)

    def step_info(self) -> StepInfo | None:
        """What the latest :meth:`act` did."""
        return self._info


class OnlineLatent:
    """A trial's belief ``q(h) = N(mean, diag(var))`` about its configuration's latent, refined online.

    Args:
        dynamics: The shared GP (fixed); layout: where ``h`` enters it; angle_idx: the state's angle dims.
        prior_mean, prior_var: ``(L,)`` the learner's belief, the prior of every update.
        update_every: Control steps between updates; generator: the Monte Carlo base samples' stream.
    """

    def __init__(self, dynamics: SparseGPDynamics, layout: LatentLayout, angle_idx: tuple[int, ...],
                 prior_mean: torch.Tensor, prior_var: torch.Tensor, update_every: int,
                 generator: torch.Generator) -> None:
        self.dynamics, self.layout, self.angle_idx = dynamics, layout, angle_idx
        self.prior_mean, self.prior_var = prior_mean, prior_var
        self.mean, self.var = prior_mean.clone(), prior_var.clone()
        self.update_every = update_every
        self.generator = generator
        self.noise_var = torch.exp(2 * dynamics.log_hyp[-1])
        self._inputs: list[torch.Tensor] = []
        self._targets: list[torch.Tensor] = []

    def add(self, x: torch.Tensor, u: torch.Tensor, x_next: torch.Tensor) -> bool:
        """Record a transition; True when it is time to update the belief."""
        z = trig_augment(x, self.angle_idx)[feature_index(x.shape[0], self.angle_idx)]
        self._inputs.append(torch.cat([z, u.reshape(-1)]))
        self._targets.append(x_next - x)
        return self.update_every > 0 and len(self._inputs) % self.update_every == 0

    def infer(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``q(h)`` from the prior and every transition of the trial so far (the shared GP fixed)."""
        self.mean, self.var = infer_latent(self.dynamics, torch.stack(self._inputs), torch.stack(self._targets),
                                           self.layout.insert_at, self.noise_var, self.prior_mean, self.prior_var,
                                           self.generator)
        return self.mean, self.var

    def scalars(self) -> dict[str, float]:
        """The belief as step scalars (``latent_mean_<i>``, ``latent_std_<i>``)."""
        out = {f"latent_mean_{i}": float(v) for i, v in enumerate(self.mean)}
        out.update({f"latent_std_{i}": float(v) ** 0.5 for i, v in enumerate(self.var)})
        return out


def planner_options(spec: GPMPCPolicySpec) -> MPCOptions:
    """The planner's options of a trial: the spec's ``mode``, ``delta`` and ``max_iters`` on the controller's
    defaults (:data:`~workers.algorithms.mpc.controller.CONTROLLER_OPTIONS`: the ``"sqp"`` solver)."""
    return replace(CONTROLLER_OPTIONS, mode=spec.mode, delta=spec.delta, max_iters=spec.max_iters)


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
    if spec.model_index >= len(art.models):
        raise SpecError(f"the trial names model {spec.model_index} of an artifact holding {len(art.models)}")
    dynamics = art.models[spec.model_index]
    extra = 0 if art.latent is None else art.latent.dim
    if (spec.latent is None) != (art.latent is None) or (spec.latent is not None and len(spec.latent.mean) != extra):
        have = "no latent" if spec.latent is None else f"a latent of {len(spec.latent.mean)} dim(s)"
        raise SpecError(f"the trial gives {have}; the model takes {extra} latent input(s)")
    if art.state_dim != robot.state_dim or art.angle_idx != tuple(robot.angle_indices):
        raise SpecError(f"the model is of {art.state_dim} states with angles {list(art.angle_idx)}; {robot.name} has "
                        f"{robot.state_dim} with angles {list(robot.angle_indices)}")
    want = robot.state_dim + extra + len(robot.angle_indices) + robot.action_dim
    if dynamics.input_dim != want:
        raise SpecError(f"the model takes {dynamics.input_dim} inputs; {robot.name} needs {want}")
    if (problem := model_problem(robot.card, robot.task_config.name, "gpmpc")) is not None:
        raise SpecError(problem)
    cost = planning_cost(robot.card, robot.task_config.name, spec.cost, spec.cost_width)
    rows = planning_constraint(spec.constraints if spec.mode != "none" else [], robot.state_dim)
    latent, prior = None, None
    if spec.latent is not None and art.latent is not None:
        if not isinstance(dynamics, SparseGPDynamics):
            raise SpecError("a latent prior needs the meta-RL model (a sparse variational GP)")
        mean = torch.tensor(spec.latent.mean, dtype=DTYPE)
        var = torch.tensor(spec.latent.var, dtype=DTYPE)
        prior = (mean, torch.diag(var))
        gen = torch.Generator().manual_seed(int(rng.integers(0, 2**62)))
        latent = OnlineLatent(dynamics, art.latent, tuple(robot.angle_indices), mean, var, spec.latent.update_every,
                              gen)
    controller = MPCController(
        dynamics, robot.angle_indices, cost, spec.horizon, torch.as_tensor(robot.action_low, dtype=DTYPE),
        torch.as_tensor(robot.action_high, dtype=DTYPE), rows, planner_options(spec),
        condition_every=spec.condition_every, latent=prior, horizon_mode=spec.horizon_mode, steps=robot.steps)
    if spec.guide is not None:
        guide = torch.tensor(spec.guide, dtype=DTYPE)
        if guide.shape[1] != robot.action_dim:
            raise SpecError(f"the guide has {guide.shape[1]} controls per step; {robot.name} has {robot.action_dim}")
        controller.guide = torch.minimum(torch.maximum(guide, controller.u_low), controller.u_high)
    noise = robot.noise_std
    obs_var = torch.full((robot.state_dim,), noise**2, dtype=DTYPE) if noise > 0 else None
    task = robot.task_config.name  # a reset start (no Gaussian on the card): step 0 is planned when it comes
    start = initial(robot.card, task)[0] if robot.card.task(task).start is not None else None
    return GPMPCPolicy(controller, obs_var, latent, rti=spec.rti, start=start)
