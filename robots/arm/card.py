"""The two-link arm's card: its facts as data, from its config (read by everything that is not its simulation).

Where it sits: :mod:`robots.cards` lists it; the spec validator, the learner's strategies, the cost and start
builders (:mod:`workers.robot_models`) and the blueprint read it. Importing it needs only :mod:`schemas`.

State ``[q1, q2, q1_dot, q2_dot]`` (shoulder and elbow angle and their rates; both angles); two torques.
The ``reach`` task's cost is PILCO's saturating cost on the hand's distance to the target: the hand
``(l1 cos q1 + l2 cos(q1 + q2), l1 sin q1 + l2 sin(q1 + q2))`` is linear in the sines and cosines of
``r = (q1, q1 + q2)``, so the cost maps the state to ``r`` first (``state_map``) and the trig features of
``r`` to the hand (``task_map``). Success: the hand within :data:`SUCCESS_RADIUS` over the last
:data:`SUCCESS_TIME` seconds.
"""

from __future__ import annotations

import math

from schemas.robots import (
    ActionDim,
    ArmConfig,
    DisplayHints,
    DistanceSuccess,
    RobotCard,
    SaturatingCostCard,
    StartDistribution,
    StateDim,
    TaskCard,
)

#: Success radius around the target (m).
SUCCESS_RADIUS = 0.02
#: Final stretch of the trial over which the hand must stay within the radius (s).
SUCCESS_TIME = 0.5
#: Per-dimension std of the start around the stretched arm at rest (rad, rad/s).
START_STD = 0.05


def hand_cost(link_lengths: tuple[float, float], target: tuple[float, float]) -> SaturatingCostCard:
    """The hand-distance cost: ``r = (q1, q1 + q2)``, ``z = [r, sin q1, cos q1, sin q12, cos q12]``, ``y = hand``."""
    l1, l2 = float(link_lengths[0]), float(link_lengths[1])
    return SaturatingCostCard(state_map=[[1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]], angles=[0, 1],
                              task_map=[[0.0, 0.0, 0.0, l1, 0.0, l2], [0.0, 0.0, l1, 0.0, l2, 0.0]],
                              target=[float(target[0]), float(target[1])])


def card(config: ArmConfig) -> RobotCard:
    """The card of the arm ``config`` (the hand geometry follows the link lengths and the target)."""
    tau = float(config.max_torque)
    reach = TaskCard(name="reach", description="bring the hand to the target and hold it there",
                     start=StartDistribution(std=dict.fromkeys(("q1", "q2", "q1_dot", "q2_dot"), START_STD)),
                     cost=hand_cost(config.link_lengths, config.target),
                     success=DistanceSuccess(radius=SUCCESS_RADIUS, steps=max(1, round(SUCCESS_TIME / config.dt))))
    pi = math.pi
    display = DisplayHints(ranges={"q1": (-pi, pi), "q2": (-pi, pi), "q1_dot": (-10.0, 10.0),
                                   "q2_dot": (-10.0, 10.0)}, eye=(0.0, -1.2, 1.6), target=(0.0, 0.0, 0.0))
    return RobotCard(
        name="arm",
        states=[StateDim(name="q1", angle=True), StateDim(name="q2", angle=True), StateDim(name="q1_dot"),
                StateDim(name="q2_dot")],
        actions=[ActionDim(name="shoulder", low=-tau, high=tau), ActionDim(name="elbow", low=-tau, high=tau)],
        dt=config.dt, noise_std=config.noise_std, tasks=[reach], display=display)
