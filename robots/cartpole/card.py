"""The cart-pole's card: its facts as data, from its config (read by everything that is not its simulation).

Where it sits: :mod:`robots.cards` lists it; the spec validator, the learner's strategies, the cost and start
builders (:mod:`workers.robot_models`), the wall guard, the blueprint and the launcher read it. Importing it
needs only :mod:`schemas` (no MuJoCo, torch or Gymnasium).

State ``[x, x_dot, theta, theta_dot]`` with ``theta = 0`` hanging down, ``theta = pi`` upright and positive
``theta`` swinging the tip towards ``+x``; one action, the force on the cart. Both tasks share PILCO's
saturating cost on the tip's distance to the upright tip ``(0, l)``: the tip ``(x + l sin theta,
-l cos theta)`` is linear in ``[x, x_dot, theta, theta_dot, sin theta, cos theta]``, which is the cost's
``task_map``. Success: the tip within :data:`SUCCESS_RADIUS` at each of the last :data:`SUCCESS_STEPS`
steps. ``task.wall_x`` sets a wall on ``x`` (the safe-exploration experiment of GP-MPC).
"""

from __future__ import annotations

import math

from schemas.robots import (
    ActionDim,
    CartPoleConfig,
    DisplayHints,
    DistanceSuccess,
    RobotCard,
    SaturatingCostCard,
    StartDistribution,
    StateDim,
    TaskCard,
    WallCard,
)

#: Success radius around the upright tip position (m).
SUCCESS_RADIUS = 0.08
#: Number of final control steps over which the tip must stay within the success radius.
SUCCESS_STEPS = 10
#: Start of each task: ``swingup`` hangs at rest with PILCO's std 0.1 everywhere, ``balance`` starts near upright.
STARTS = {
    "swingup": StartDistribution(std={"x": 0.1, "x_dot": 0.1, "theta": 0.1, "theta_dot": 0.1}),
    "balance": StartDistribution(mean={"theta": math.pi}, std={"x": 0.05, "x_dot": 0.05, "theta": 0.1,
                                                               "theta_dot": 0.1}),
}


def tip_cost(pole_length: float) -> SaturatingCostCard:
    """The tip-distance cost: ``y = (x + l sin theta, -l cos theta)`` against the upright tip ``(0, l)``."""
    l = float(pole_length)
    return SaturatingCostCard(angles=[2], task_map=[[1.0, 0.0, 0.0, 0.0, l, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, -l]],
                              target=[0.0, l])


def card(config: CartPoleConfig) -> RobotCard:
    """The card of the cart-pole ``config`` (the tip geometry follows ``pole_length``, the bounds ``max_force``)."""
    f = float(config.max_force)
    cost = tip_cost(config.pole_length)
    tasks = [TaskCard(name=name, description=what, start=STARTS[name], cost=cost,
                      success=DistanceSuccess(radius=SUCCESS_RADIUS, steps=SUCCESS_STEPS))
             for name, what in (("swingup", "swing the pole up from hanging and hold it upright over the origin"),
                                ("balance", "hold the pole upright over the origin from near upright"))]
    # Half the deceleration the force alone would give: a swinging pole pushes the cart as hard as the motor.
    wall = WallCard(state="x", rate="x_dot", decel=0.5 * f / float(config.cart_mass + config.pole_mass), force=f)
    pi = math.pi
    display = DisplayHints(ranges={"x": (-2.0, 2.0), "x_dot": (-5.0, 5.0), "theta": (-2 * pi, 2 * pi),
                                   "theta_dot": (-15.0, 15.0)},
                           track="cart", eye=(0.0, -2.6, 0.6), target=(0.0, 0.0, 0.0))
    return RobotCard(
        name="cartpole",
        states=[StateDim(name="x"), StateDim(name="x_dot"), StateDim(name="theta", angle=True),
                StateDim(name="theta_dot")],
        actions=[ActionDim(name="force", low=-f, high=f)],
        dt=config.dt, noise_std=config.noise_std, tasks=tasks, walls=[wall], display=display)
