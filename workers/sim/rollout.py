"""One trial on a simulated robot: the rollout a sim worker runs for a leased job (step 4 of the loop).

:func:`run_rollout` builds the robot and the policy from a :class:`schemas.messages.RolloutJob`,
runs ``T = round(duration_s / dt)`` control steps and returns a :class:`~workers.recording.Trajectory`
holding the arrays and the :class:`schemas.messages.TrialResult` the worker reports (and records to
MCAP with :mod:`workers.recording`).

Randomness. Everything random comes from ``np.random.default_rng(job.trial.seed)``: the root
generator spawns two independent children, one for the robot (initial state, measurement noise) and
one for the policy. The same seed therefore gives the same trajectory, and — whatever the policy
draws — the same initial state and noise sequence (common random numbers across candidate policies).

Timing and indexing. ``states[k]`` is the observation at ``t_k = k dt`` (``k = 0..T``), ``actions[k]``
the (clipped) action held over ``[t_k, t_{k+1})`` and ``costs[k] = cost(states[k + 1])``, the cost of
the state that action reached; ``total_cost = sum(costs)``. Like on a real robot, costs and success
are computed from the observed states (equal to the physical ones when ``noise_std = 0``). The result's
behaviour descriptor (``result.descriptor``, the biped's duty factors; ``None`` for a robot without one) is the
robot's own, over the steps it simulated (:meth:`robots.base.Robot.descriptor`).

Pacing. With ``realtime > 0`` (the worker's ``--realtime``) each control step takes ``dt / realtime`` of
wall time: the policy acts on the state, the simulator steps at once, and the rest of the period goes to
the policy's optional ``prepare(deadline)`` hook (:class:`~workers.sim.policies.PreparingPolicy`: GP-MPC's
real-time iteration), the ``time.perf_counter()`` deadline being the next step's start; then the rollout
sleeps to it. Unpaced the hook still runs after each step (``deadline=None``: the policy's iteration budget
only), and once before the first step in both cases.

Violations. A step whose true state breaks a hard constraint of the task (the cart-pole's wall,
``task.wall_x``) ends the trial: ``result.violated`` and ``result.violation_step`` say so, the trial is
not a success, and the steps it cut off are charged at the task's maximum step cost (added to the
violating step's cost), so an aborted trial never looks cheaper than a finished one.

Early ends. A trial that reaches a terminal state before its last step (the biped fell; a Gymnasium
environment's ``terminated``, or its ``truncated`` time limit) stops there; ``result.ended`` says which
(``robots.base.Robot.end_reason``). An environment's ``terminated`` on a task with a saturating cost (a pole that
fell) charges the steps it cut off at the maximum step cost, as a violation does; a task that scores itself (the
biped's fall penalty, a reward) and a truncation charge nothing more.

Failures. A non-finite action or an unstable simulation ends the trial early with a failed result
(``failure_reason`` set, ``success = False``) rather than an exception; the arrays hold the steps done
before it. ``should_stop`` returning true abandons the trial the same way (reason ``"cancelled"``).
Invalid specs (e.g. wrong gain shapes) raise :class:`schemas.errors.SpecError`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Literal

import numpy as np

from robots.base import Robot, SimulationDiverged
from robots.registry import make_robot
from schemas.messages import RolloutJob, TrialResult
from workers.recording import Trajectory
from workers.sim.policies import PolicyContext, PreparingPolicy, ReportingPolicy, StepInfo, build_policy

#: ``on_step(robot, k, state, action, cost)``, called after control step ``k`` (``state`` is the
#: observation reached by ``action``); e.g. for streaming MuJoCo geometry from ``robot.data``.
StepCallback = Callable[[Robot, int, np.ndarray, np.ndarray, float], None]

#: ``on_info(k, info)``: what a reporting policy (GP-MPC) said about control step ``k`` (its plan).
InfoCallback = Callable[[int, StepInfo], None]

CANCELLED = "cancelled"


def trial_generators(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """The robot's and the policy's generators of a trial, both spawned from ``default_rng(seed)``.

    Args:
        seed: The trial seed.

    Returns:
        ``(robot_rng, policy_rng)``.
    """
    robot_rng, policy_rng = np.random.default_rng(seed).spawn(2)
    return robot_rng, policy_rng


def run_rollout(job: RolloutJob, should_stop: Callable[[], bool] | None = None, *,
                on_step: StepCallback | None = None, on_info: InfoCallback | None = None,
                context: PolicyContext | None = None, realtime: float = 0.0) -> Trajectory:
    """Run one trial of a rollout job.

    Args:
        job: Robot and task configs, and the trial (policy spec and seed).
        should_stop: Polled before every control step; returning true abandons the trial (the
            worker's lease was cancelled or lost).
        on_step: Optional per-step callback (see :data:`StepCallback`).
        on_info: Optional callback of what a reporting policy (GP-MPC) said about each step
            (see :data:`InfoCallback`); its scalars are also kept in ``Trajectory.step_info``.
        context: What the worker resolved for the policy (a model artifact).
        realtime: Pace the simulation at this multiple of real time: control step ``k`` starts at
            ``k dt / realtime`` of wall time after the first (0: as fast as it goes, the default).

    Returns:
        The :class:`Trajectory`; failures and cancellation show in ``result.failure_reason``.

    Raises:
        SpecError: if the policy spec is unknown or does not fit the robot.
    """
    robot = make_robot(job.robot, job.task)
    robot_rng, policy_rng = trial_generators(job.trial.seed)
    policy = build_policy(job.trial.policy, robot, policy_rng, context)
    reporting = policy if isinstance(policy, ReportingPolicy) else None
    infos: list[dict[str, float]] = []

    horizon = robot.steps
    states = np.empty((horizon + 1, robot.state_dim))
    actions = np.empty((horizon, robot.action_dim))
    costs = np.empty(horizon)
    states[0] = state = robot.reset(robot_rng)
    done, failure, cancelled, violation_step = 0, None, False, None
    ended: Literal["terminated", "truncated"] | None = None
    prepare = policy.prepare if isinstance(policy, PreparingPolicy) else None
    if prepare is not None:  # before the trial (not paced): the first step's preparation
        prepare(None)
    period = robot.dt / realtime if realtime > 0 else 0.0
    start, wall_start = time.perf_counter(), time.time_ns()  # the wall start: the trial file's log time of step 0
    for k in range(horizon):
        if should_stop is not None and should_stop():
            failure, cancelled = CANCELLED, True
            break
        raw = np.asarray(policy.act(state.copy(), k), dtype=np.float64).reshape(-1)
        if reporting is not None:
            info = reporting.step_info()
            infos.append(dict(info.scalars) if info is not None else {})
            if info is not None and on_info is not None:
                on_info(k, info)
        if raw.shape != (robot.action_dim,) or not np.all(np.isfinite(raw)):
            failure = f"policy returned an invalid action at step {k}: {raw.tolist()}"
            break
        action = robot.clip_action(raw)
        try:
            state, cost, terminated = robot.step(action)
        except SimulationDiverged as e:
            failure = f"simulation diverged at step {k}: {e}"
            break
        if not np.all(np.isfinite(state)):
            failure = f"simulation diverged at step {k}: non-finite observation {state.tolist()}"
            break
        if robot.violated:  # the wall: the trial ends, the steps it cut off cost the most a step can
            violation_step = k + 1
            cost += (horizon - violation_step) * robot.task.max_step_cost
        states[k + 1], actions[k], costs[k] = state, action, cost
        done = k + 1
        if on_step is not None:
            on_step(robot, k, state, action, cost)
        if terminated:  # e.g. the biped fell: the fall is in the cost, the rest is not simulated
            reason = robot.end_reason if done < horizon else None
            ended = "truncated" if reason == "truncated" else "terminated" if reason == "terminated" else None
            if ended == "terminated" and robot.card.task(robot.task.name).cost is not None:
                # An environment's own end (a fallen pole) on a saturating-cost task: the steps it cut off cost
                # the most a step can, as a violation's do, so that ending early never pays.
                costs[k] += (horizon - done) * robot.task.max_step_cost
            break
        due = start + (k + 1) * period
        if prepare is not None and k + 1 < horizon:  # the rest of the control period: prepare the next step
            prepare(due if period > 0 else None)
        if period > 0 and (delay := due - time.perf_counter()) > 0:
            time.sleep(delay)

    states, actions, costs = states[: done + 1], actions[:done], costs[:done]
    result = TrialResult(
        total_cost=float(np.sum(costs)),
        success=failure is None and violation_step is None and robot.success(states[1:]),
        steps=done,
        interaction_s=done * robot.dt,
        failure_reason=failure,
        violated=violation_step is not None,
        violation_step=violation_step,
        ended=ended,
        descriptor=robot.descriptor(),
    )
    return Trajectory(
        states=states,
        actions=actions,
        costs=costs,
        times=np.arange(done + 1) * robot.dt,
        result=result,
        dt=robot.dt,
        state_names=tuple(robot.state_names),
        cancelled=cancelled,
        step_info=infos[:done] if reporting is not None else None,
        wall_start_ns=wall_start,
    )
