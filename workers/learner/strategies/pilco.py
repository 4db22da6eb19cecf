"""PILCO policy search (``algorithm.kind == "pilco"``, step 5 of the loop).

Iteration 0 proposes ``initial_random_trials`` random-action rollouts. Every later learn job:

1. fits the GP dynamics model on every usable trial's MCAP file
   (:func:`workers.learner.strategies.dynamics.fit_dynamics`, shared with GP-MPC);
2. builds the task's cost in closed form; for each of the task's constraints (a wall on the track,
   ``task.wall_x``; the card's linear state constraints) the cost also charges :data:`WALL_PENALTY` times the
   predicted probability of breaking it, which is how PILCO is made to respect the wall in the GP-MPC paper's
   comparison; the start is the card's Gaussian, or for a ``start: reset`` task one fitted to the trials'
   first states (:func:`~workers.learner.strategies.dynamics.start_of`);
3. starts from the policy of the latest PILCO trial (or a fresh :meth:`RBFPolicy.initial` /
   :meth:`LinearPolicy.initial`) and minimises the predicted cost ``J`` over the horizon with L-BFGS
   (:func:`workers.algorithms.pilco.policy_search.optimise_policy`); with ``fresh_starts`` it first screens that warm
   start beside fresh initial policies in one batched L-BFGS and continues the best predicted ``J``; when
   the learning has stalled (:func:`stalled`: the last ``stall_trials`` learned trials failed without
   lowering the real cost, and this optimisation lowered the predicted ``J`` of the warm start by less than
   ``stall_rel_tol`` too) it optimises again with the warm start left out, re-initialising from the fresh
   policies, and proposes that;
4. proposes one trial with the optimised policy, shipped in its typed form (``to_params()``), and the
   predicted state trajectory (mean and covariance per step) so that the real rollout can be held
   against it.

The robot-specific pieces (initial state distribution, cost, constraints) come from the robot's card through
:mod:`workers.robot_models`. Randomness comes only from
generators seeded from ``(spec.seed, iteration)``: the same job always gets the same proposal (on the
same thread count).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import torch

from robots.cards import card_for
from schemas.algorithms import PilcoConfig
from schemas.messages import LearnJob, Proposal, TrialRecord
from schemas.policy_params import PilcoParams
from schemas.predictions import PolicyPrediction
from schemas.robots import RobotCard
from schemas.specs import PilcoPolicySpec, TrialSpec
from workers.algorithms.gp.dynamics import GPTrainConfig
from workers.algorithms.pilco.policies import LinearPolicy, Policy, RBFPolicy, policy_from_params
from workers.algorithms.pilco.policy_search import PolicyOptResult, fresh_starts, optimise_policy
from workers.learner.strategies.base import Strategy, StrategyError, TrialData
from workers.learner.strategies.dynamics import fit_diagnostics, fit_dynamics, start_of
from workers.learner.strategies.observations import is_usable
from workers.learner.strategies.seeding import random_first, stream_seed, trial_seeds
from workers.robot_models import model_problem, task_cost

DTYPE = torch.float64
Tensor = torch.Tensor
#: Expected-cost penalty per step for the predicted probability of being beyond the track's wall: as much
#: as a step can cost otherwise (the saturating cost is below 1), so a plan that crosses the wall pays
#: about double for every step it spends there (a real trial ends there, charged 1 per step cut off).
WALL_PENALTY = 1.0

# --------------------------------------------------------------------------------------- strategy


def latest_pilco_params(trials: Sequence[TrialRecord]) -> PilcoParams | None:
    """The policy params of the most recent PILCO trial (``None`` when there is none)."""
    for t in reversed(trials):
        if isinstance(t.spec.policy, PilcoPolicySpec):
            return t.spec.policy.params
    return None


def stalled(trials: Sequence[TrialRecord], k: int, rel_tol: float) -> bool:
    """Whether PILCO's learning has stalled: the last ``k`` finished learned (PILCO-policy) trials all
    failed, and the best real total cost among them is not below ``(1 - rel_tol)`` times the best of the
    learned trials before them (there must be at least one). ``k = 0``: never."""
    if k < 1:
        return False
    learned = [t for t in trials if isinstance(t.spec.policy, PilcoPolicySpec) and t.result is not None]
    if len(learned) <= k:
        return False
    recent, earlier = learned[-k:], learned[:-k]
    if any(t.result is not None and t.result.success for t in recent):
        return False
    best_recent = min(t.result.total_cost for t in recent if t.result is not None)
    best_before = min(t.result.total_cost for t in earlier if t.result is not None)
    return not best_recent < best_before - rel_tol * abs(best_before)


class PilcoStrategy(Strategy[PilcoConfig]):
    """PILCO: GP dynamics, moment-matched long-term prediction and gradient-based policy search."""

    config_type = PilcoConfig
    reads_trial_files = True

    def propose_for(self, job: LearnJob, config: PilcoConfig, data: TrialData | None) -> Proposal:
        """Random trials first, then one optimised policy per learn job.

        Args:
            job: The learn job (budget left).
            config: Its ``spec.algorithm``.
            data: Trial trajectories; required once trials have finished.

        Returns:
            The proposal: random-action trials, or one trial with the optimised policy.

        Raises:
            StrategyError: The robot's task has no start and cost on its card, or trials have finished and
                ``data`` is ``None``.
        """
        if (problem := model_problem(card_for(job.spec.robot), job.spec.task.name, "pilco")) is not None:
            raise StrategyError(problem)
        usable = [t for t in job.trials if is_usable(t)]
        if job.iteration == 0 or not usable:
            return random_first(job, config.initial_random_trials, usable, self.kind)
        if data is None:
            raise StrategyError("pilco needs the trial trajectories (a TrialData accessor)")
        return self._learn(job, config, usable, data)

    def _learn(self, job: LearnJob, config: PilcoConfig, usable: list[TrialRecord], data: TrialData) -> Proposal:
        t0 = time.perf_counter()
        seed, it = job.spec.seed, job.iteration
        robot = card_for(job.spec.robot)
        gp_config = GPTrainConfig(iterations=config.gp_iters, restarts=config.gp_restarts,
                                  optimizer=config.gp_optimizer, sparse_threshold=config.sparse_threshold,
                                  inducing_iters=config.inducing_iters)
        dyn, n_trials = fit_dynamics(job, robot, usable, data, gp_config, "pilco.gp")
        t_gp = time.perf_counter()

        m0, s0 = start_of(job, robot, usable, data)
        width = config.cost_width if config.cost_width is not None else job.spec.task.cost_width
        cost = task_cost(robot, job.spec.task, width, wall_penalty=WALL_PENALTY)
        dt = robot.dt
        horizon = max(1, round((config.horizon_s if config.horizon_s is not None else job.spec.task.duration_s) / dt))
        policy, warm = self._initial_policy(job, config, robot, m0, s0)
        noise = robot.noise_std
        obs_noise = torch.full((robot.state_dim,), noise**2, dtype=DTYPE) if noise > 0 else None
        candidates = None
        if config.fresh_starts > 0:
            gen = torch.Generator().manual_seed(stream_seed(seed, it, "pilco.fresh"))
            candidates = fresh_starts(policy, m0, s0, config.fresh_starts, gen)

        def optimise(keep_start: bool) -> PolicyOptResult:
            return optimise_policy(policy, dyn, m0, s0, cost, horizon,
                                   generator=torch.Generator().manual_seed(stream_seed(seed, it, "pilco.opt")),
                                   iterations=config.optimiser_iters, restarts=config.restarts,
                                   obs_noise_var=obs_noise, rel_tol=config.optimiser_rel_tol, candidates=candidates,
                                   screen_iters=config.screen_iters, keep_start=keep_start)

        result = optimise(True)
        gain = (result.J_before - result.J_after) / abs(result.J_before) if result.J_before else math.inf
        reinit = (candidates is not None and warm and not gain >= config.stall_rel_tol
                  and stalled(job.trials, config.stall_trials, config.stall_rel_tol))
        if reinit:  # the warm start's basin has stopped paying: start again from fresh policies
            result = optimise(False)
        t_opt = time.perf_counter()

        spec = PilcoPolicySpec(params=result.policy.to_params())
        trial = TrialSpec(policy=spec, seed=trial_seeds(seed, it, 1)[0], iteration=it)
        n = int(dyn.inputs.shape[0])
        diagnostics = fit_diagnostics(dyn, robot, n_trials)
        diagnostics.update({
            "gp_seconds": t_gp - t0, "opt_seconds": t_opt - t_gp, "learn_seconds": time.perf_counter() - t0,
            "J_before": result.J_before, "J_after": result.J_after, "evaluations": float(result.evaluations),
            "horizon_steps": float(horizon), "warm_start": float(warm), "reinitialised": float(reinit),
        })
        if result.chosen >= 0:  # which screened start went on (0: the warm start unless re-initialised)
            diagnostics["screen_chosen"] = float(result.chosen)
            diagnostics["screen_best_J"] = min(result.screen_J)
        diagnostics = {k: v for k, v in diagnostics.items() if math.isfinite(v)}
        return Proposal(
            iteration=it,
            trials=[trial],
            message=f"pilco: J {result.J_before:.1f} -> {result.J_after:.1f} (iteration {it}, n={n})",
            expected_cost_before=result.J_before if math.isfinite(result.J_before) else None,
            expected_cost_after=result.J_after if math.isfinite(result.J_after) else None,
            diagnostics=diagnostics,
            predictions=prediction_report(result, dt, robot.state_names),
        )

    def _initial_policy(self, job: LearnJob, config: PilcoConfig, robot: RobotCard, m0: Tensor,
                        s0: Tensor) -> tuple[Policy, bool]:
        """The previous PILCO policy when it fits the config and robot, else a fresh one (and which)."""
        u_max = torch.as_tensor(robot.action_high, dtype=DTYPE)
        angles = tuple(robot.angle_indices)
        params = latest_pilco_params(job.trials)
        if params is not None:
            try:
                prev = policy_from_params(params)
            except (ValueError, TypeError, KeyError, RuntimeError):
                prev = None
            if (prev is not None and prev.kind == config.policy and prev.state_dim == robot.state_dim
                    and tuple(prev.angle_idx) == angles and torch.equal(prev.u_max, u_max)
                    and (not isinstance(prev, RBFPolicy) or prev.centres.shape[0] == config.n_basis)
                    and bool(torch.isfinite(prev.to_flat()).all())):
                return prev, True
        gen = torch.Generator().manual_seed(stream_seed(job.spec.seed, 0, "pilco.policy"))
        if config.policy == "rbf":
            return RBFPolicy.initial(m0, s0, u_max, config.n_basis, gen, angle_idx=angles), False
        return LinearPolicy.initial(robot.state_dim, u_max, angle_idx=angles), False


def prediction_report(result: PolicyOptResult, dt: float, state_names: Sequence[str]) -> PolicyPrediction:
    """The predicted trajectory: ``means`` ``(H+1) x S``, ``covs`` ``(H+1) x S x S``, ``stds``
    ``(H+1) x S`` (square roots of the diagonals), ``expected_costs`` ``H`` (``E[c(x_t)]``, ``t = 1..H``),
    the control period ``dt`` and the ``state_names``. Row ``t`` is the state at ``t * dt``."""
    pred = result.prediction
    covs = 0.5 * (pred.covs + pred.covs.transpose(-1, -2))
    stds = torch.diagonal(covs, dim1=-2, dim2=-1).clamp_min(0.0).sqrt()
    return PolicyPrediction(means=pred.means.tolist(), covs=covs.tolist(), stds=stds.tolist(),
                            expected_costs=pred.costs.tolist(), dt=float(dt), state_names=list(state_names))
