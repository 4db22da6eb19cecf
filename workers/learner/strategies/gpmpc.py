"""GP-MPC (``algorithm.kind == "gpmpc"``, step 5 of the loop): fit the GP, ship the model, plan on the worker.

Kamthe & Deisenroth, "Data-Efficient Reinforcement Learning with Probabilistic Model Predictive
Control" (AISTATS 2018). Iteration 0 proposes ``initial_random_trials`` random-action rollouts (the
paper starts from one random trial). Every later learn job:

1. fits the GP dynamics hyperparameters on all usable trials (:func:`.dynamics.fit_dynamics`, the same
   model as PILCO's: exact up to ``sparse_points`` points, past them FITC on ``sparse_points`` optimised
   pseudo-inputs with the hyperparameters refined on all the data), and scores the model the newest trial
   planned with on that trial's transitions (:func:`.dynamics.heldout_nlpd`, diagnostics
   ``model_nlpd_heldout``; ``model_points``, ``model_sparse`` describe the model shipped now);
2. serialises the model as a safetensors artifact (:mod:`workers.model_artifacts`) that travels with
   the proposal (``Proposal.model_b64``; the orchestrator stores it) and is named by the trial's
   :class:`~schemas.gpmpc.GPMPCPolicySpec` (iteration, sha256, size);
3. proposes one trial whose controller plans at every control step on the worker under the control
   bounds and the state constraints: the spec's ``constraints`` plus the task's (its card's linear state
   constraints and its wall, ``task.wall_x``),
   in ``constraint_mode`` ``chance`` (each constraint holds with probability ``1 - delta`` under the
   predicted Gaussian), ``mean`` or ``none``; the worker conditions the GP on each new transition
   during the trial without refitting;
4. reports, as the proposal's predictions, the first plan from the start distribution (the card's, or for a
   ``start: reset`` task one fitted to the trials' first states; the open-loop
   tube over the horizon the worker will start from) with its expected cost.

Randomness comes only from generators seeded from ``(spec.seed, iteration)``.
"""

from __future__ import annotations

import base64
import time
from typing import Any

import torch

from robots.cards import card_for
from schemas.gpmpc import GPMPCConfig, GPMPCPolicySpec
from schemas.messages import LearnJob, Proposal
from schemas.predictions import FirstPlan
from schemas.specs import TrialSpec
from workers.algorithms.gp.dynamics import GPTrainConfig
from workers.algorithms.mpc import MPCOptions, MPCSolution, solve_mpc
from workers.learner.strategies.base import Strategy, StrategyError, TrialData
from workers.learner.strategies.dynamics import fit_diagnostics, fit_dynamics, heldout_nlpd, start_of
from workers.learner.strategies.observations import is_usable
from workers.learner.strategies.seeding import random_first, stream_seed, trial_seeds
from workers.model_artifacts import model_ref, model_to_bytes
from workers.robot_models import model_problem, planning_constraint, planning_cost, task_constraints

DTYPE = torch.float64


class GPMPCStrategy(Strategy[GPMPCConfig]):
    """GP-MPC: random trials first, then after every trial a refitted GP shipped to a planning controller."""

    config_type = GPMPCConfig
    reads_trial_files = True

    def propose_for(self, job: LearnJob, config: GPMPCConfig, data: TrialData | None) -> Proposal:
        """Random-action trials first, then one GP-MPC trial per learn job.

        Raises:
            StrategyError: the robot's task has no start and cost on its card, or trials have finished and
                ``data`` is ``None``.
        """
        if (problem := model_problem(card_for(job.spec.robot), job.spec.task.name, "gpmpc")) is not None:
            raise StrategyError(problem)
        usable = [t for t in job.trials if is_usable(t)]  # a trial that hit the wall is data too
        if job.iteration == 0 or not usable:
            return random_first(job, config.initial_random_trials, usable, self.kind)
        if data is None:
            raise StrategyError("gpmpc needs the trial trajectories (a TrialData accessor)")
        return self._learn(job, config, usable, data)

    def _learn(self, job: LearnJob, config: GPMPCConfig, usable: list[Any], data: TrialData) -> Proposal:
        t0 = time.perf_counter()
        it = job.iteration
        robot = card_for(job.spec.robot)
        gp_config = GPTrainConfig(iterations=config.gp_iters, restarts=config.gp_restarts,
                                  sparse_threshold=config.sparse_points, n_inducing=config.sparse_points,
                                  inducing_iters=config.inducing_iters, full_data_iters=config.full_data_iters)
        dyn, n_trials = fit_dynamics(job, robot, usable, data, gp_config, "gpmpc.gp")
        t_gp = time.perf_counter()
        scored = heldout_nlpd(job, robot, usable, data, dyn)  # the model the newest trial planned with
        blob = model_to_bytes(dyn, robot.state_dim, robot.angle_indices)
        width = config.cost_width if config.cost_width is not None else job.spec.task.cost_width
        constraints = [*config.constraints, *task_constraints(robot, job.spec.task)]
        m0, s0 = start_of(job, robot, usable, data)
        cost = planning_cost(robot, job.spec.task.name, config.cost, width)
        low = torch.as_tensor(robot.action_low, dtype=DTYPE)
        high = torch.as_tensor(robot.action_high, dtype=DTYPE)
        rows = planning_constraint(constraints if config.constraint_mode != "none" else [], robot.state_dim)
        guide = None
        steps = job.spec.task.steps(robot.dt)
        if config.guide_iters > 0:
            guide = whole_trial_plan(job, config, dyn, robot.angle_indices, cost, steps, low, high, rows, m0, s0)
        spec = GPMPCPolicySpec(model=model_ref(blob, it), horizon=config.horizon, mode=config.constraint_mode,
                               delta=config.delta, constraints=constraints, cost_width=width, cost=config.cost,
                               max_iters=config.max_iters, condition_every=config.condition_every,
                               guide=None if guide is None else guide.controls.tolist(),
                               horizon_mode=config.horizon_mode, rti=config.rti)
        h0, warm, tail = first_window(config.horizon, config.horizon_mode, steps, guide)
        options = MPCOptions(mode=config.constraint_mode, delta=config.delta, max_iters=config.max_iters)
        plan = solve_mpc(m0, s0, dyn, robot.angle_indices, cost, h0, low, high, rows, options,
                         warm_start=warm, tail=tail)
        t_plan = time.perf_counter()
        diagnostics = fit_diagnostics(dyn, robot, n_trials)
        diagnostics.update({**scored, "model_points": float(dyn.inputs.shape[0]), "model_sparse": float(dyn.sparse)})
        diagnostics.update({"gp_seconds": t_gp - t0, "first_plan_seconds": t_plan - t_gp,
                            "learn_seconds": time.perf_counter() - t0, "model_bytes": float(len(blob)),
                            "first_plan_feasible": float(plan.feasible), "horizon_steps": float(h0)})
        if guide is not None:
            diagnostics.update({"guide_expected_cost": guide.expected_cost, "guide_feasible": float(guide.feasible)})
        n = int(dyn.inputs.shape[0])
        return Proposal(
            iteration=it,
            trials=[TrialSpec(policy=spec, seed=trial_seeds(job.spec.seed, it, 1)[0], iteration=it)],
            message=(f"gpmpc: GP on n={n} ({'FITC M=' + str(dyn.support.shape[0]) if dyn.sparse else 'exact'}), "
                     f"horizon {config.horizon}, {config.constraint_mode} constraints (iteration {it})"),
            expected_cost_after=plan.expected_cost,
            diagnostics=diagnostics,
            predictions=plan_report(plan, robot.dt, robot.state_names),
            model_b64=base64.b64encode(blob).decode(),
        )


def whole_trial_plan(job: LearnJob, config: GPMPCConfig, dyn: Any, angles: tuple[int, ...], cost: Any, steps: int,
                     low: torch.Tensor, high: torch.Tensor, rows: Any, m0: torch.Tensor,
                     s0: torch.Tensor) -> MPCSolution:
    """The open-loop plan of the whole trial from the start distribution that guides the worker's warm starts.

    A receding horizon of ``horizon`` steps cannot see far enough ahead to pump energy into a hanging
    pole (the saturating cost is flat far from the goal), so the learner, which has seconds, solves the
    whole trial once with ``guide_iters`` iterations from ``guide_restarts`` starts (the last guide, zero
    controls, then uniform draws seeded from the spec's seed and the iteration) and keeps the best
    feasible plan (else the least violating one). The worker still plans every step itself.
    """
    gen = torch.Generator().manual_seed(stream_seed(job.spec.seed, job.iteration, "gpmpc.guide"))
    starts: list[torch.Tensor] = []
    for t in reversed(job.trials):
        pol = t.spec.policy
        if isinstance(pol, GPMPCPolicySpec) and pol.guide is not None:
            prev = torch.tensor(pol.guide, dtype=DTYPE)
            if prev.shape == (steps, low.shape[0]):
                starts.append(prev)
            break
    starts.append(torch.zeros(steps, low.shape[0], dtype=DTYPE))
    while len(starts) < config.guide_restarts:
        starts.append(low + (high - low) * torch.rand(steps, low.shape[0], generator=gen, dtype=DTYPE))
    best: MPCSolution | None = None
    options = MPCOptions(mode=config.constraint_mode, delta=config.delta, max_iters=config.guide_iters)
    for warm in starts[: config.guide_restarts]:
        sol = solve_mpc(m0, s0, dyn, angles, cost, steps, low, high, rows, options, warm_start=warm)
        if best is None or (sol.feasible, -sol.max_violation, -sol.expected_cost) > (
                best.feasible, -best.max_violation, -best.expected_cost):
            best = sol
    assert best is not None
    return best


def first_window(horizon: int, mode: str, steps: int, guide: MPCSolution | None
                 ) -> tuple[int, torch.Tensor | None, torch.Tensor | None]:
    """The worker's first step as the controller plans it (``MPCController`` at ``t = 0``): the horizon
    ``H_0`` (``max(horizon, T)`` in ``"to_end"`` mode), the warm start from the time-aligned guide and, in
    ``"terminal"`` mode, the guide's tail held fixed."""
    h0 = max(horizon, steps) if mode == "to_end" else horizon
    if guide is None:
        return h0, None, None
    g = guide.controls
    warm = g[torch.clamp(torch.arange(h0), max=g.shape[0] - 1)]
    tail = g[h0:steps] if mode == "terminal" and h0 < min(steps, g.shape[0]) else None
    return h0, warm, tail


def plan_report(plan: MPCSolution, dt: float, state_names: tuple[str, ...]) -> FirstPlan:
    """The first plan: ``means`` ``(H+1) x S``, ``covs``, ``stds``, ``expected_costs`` ``H``, the planned
    ``controls`` ``H x U``, whether it is ``feasible``, ``dt`` and the ``state_names``."""
    pred = plan.prediction
    covs = 0.5 * (pred.covs + pred.covs.transpose(-1, -2))
    stds = torch.diagonal(covs, dim1=-2, dim2=-1).clamp_min(0.0).sqrt()
    return FirstPlan(means=pred.means.tolist(), covs=covs.tolist(), stds=stds.tolist(),
                     expected_costs=pred.expected_costs.tolist(), controls=plan.controls.tolist(),
                     feasible=bool(plan.feasible), dt=float(dt), state_names=list(state_names))
