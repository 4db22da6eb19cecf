"""The MuJoCo cart-pole reproduces the PILCO cart-pole ODE (uniform rod, viscous cart friction).

Equations of motion (Lagrange; cart mass M, rod mass m, rod length l, pivot at the cart, pole inertia
``m l^2 / 3`` about the pivot, cart friction b, force u, ``theta = 0`` hanging)::

    (4 (M + m) - 3 m cos^2 th) x_dd  = 2 m l th_d^2 sin th + 3 m g sin th cos th + 4 u - 4 b x_d
    (4 (M + m) - 3 m cos^2 th) th_dd = -(3 m l th_d^2 sin th cos th + 6 (M + m) g sin th
                                         + 6 (u - b x_d) cos th) / l

These are the equations of PILCO's ``dynamics_cp.m``. They are integrated here with a fine-step RK4
under zero-order-hold control and compared with the robot's trajectory at every control step.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from robots.cartpole.model import GRAVITY
from robots.cartpole.robot import CartPole
from schemas.robots import CartPoleConfig
from schemas.specs import TaskConfig


def pilco_cartpole_ode(s: np.ndarray, u: float, cfg: CartPoleConfig) -> np.ndarray:
    """Time derivative of ``[x, x_dot, theta, theta_dot]`` under force ``u``."""
    big_m, m, l, b, g = cfg.cart_mass, cfg.pole_mass, cfg.pole_length, cfg.friction, GRAVITY
    _, xd, th, thd = s
    sin, cos = math.sin(th), math.cos(th)
    den = 4.0 * (big_m + m) - 3.0 * m * cos**2
    xdd = (2.0 * m * l * thd**2 * sin + 3.0 * m * g * sin * cos + 4.0 * u - 4.0 * b * xd) / den
    thdd = -(3.0 * m * l * thd**2 * sin * cos + 6.0 * (big_m + m) * g * sin + 6.0 * (u - b * xd) * cos) / (
        l * den
    )
    return np.array([xd, xdd, thd, thdd])


def integrate_zoh(s0: np.ndarray, forces: np.ndarray, cfg: CartPoleConfig, h: float = 1e-3) -> np.ndarray:
    """RK4 with step ``h`` under zero-order hold; returns the ``(T + 1, 4)`` states at control steps."""
    n = round(cfg.dt / h)
    h = cfg.dt / n
    out = [np.array(s0, dtype=np.float64)]
    s = out[0].copy()
    for u in forces:
        for _ in range(n):
            k1 = pilco_cartpole_ode(s, u, cfg)
            k2 = pilco_cartpole_ode(s + 0.5 * h * k1, u, cfg)
            k3 = pilco_cartpole_ode(s + 0.5 * h * k2, u, cfg)
            k4 = pilco_cartpole_ode(s + h * k3, u, cfg)
            s = s + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        out.append(s.copy())
    return np.array(out)


def mujoco_trajectory(robot: CartPole, s0: np.ndarray, forces: np.ndarray) -> np.ndarray:
    robot.reset(np.random.default_rng(0))
    robot.set_state(s0)
    states = [robot.state]
    for u in forces:
        states.append(robot.step(np.array([u]))[0])
    return np.array(states)


#: (config, initial state, tolerance on the max abs error over 3 s). The near-upright start is unstable,
#: so integration error grows faster there; with 100 sub-steps MuJoCo's RK4 uses the reference's own
#: step size and the two agree to rounding, which shows the model *is* the ODE.
CASES = [
    (CartPoleConfig(), np.array([0.0, 0.0, 0.0, 0.0]), 1e-4),
    (CartPoleConfig(), np.array([0.1, -0.2, math.pi - 0.1, 0.3]), 1e-3),
    (CartPoleConfig(cart_mass=1.0, pole_mass=0.2, pole_length=1.0, friction=0.5), np.array([0, 0, 1.0, 0]), 1e-4),
    (CartPoleConfig(substeps=100), np.array([0.1, -0.2, math.pi - 0.1, 0.3]), 1e-10),
]


@pytest.mark.parametrize(("cfg", "s0", "tol"), CASES)
def test_mujoco_matches_pilco_ode(cfg: CartPoleConfig, s0: np.ndarray, tol: float) -> None:
    forces = np.random.default_rng(42).uniform(-cfg.max_force, cfg.max_force, size=30)  # 3 s
    robot = CartPole(cfg, TaskConfig(name="swingup", duration_s=3.0))
    sim = mujoco_trajectory(robot, s0, forces)
    err = np.max(np.abs(sim - integrate_zoh(s0, forces, cfg)))
    assert err < tol, f"max abs error {err:.3e}"
    assert np.ptp(sim[:, 2]) > 0.5  # the pole really moved


def test_forces_beyond_bounds_act_clipped() -> None:
    cfg = CartPoleConfig()
    forces = np.random.default_rng(1).uniform(-30.0, 30.0, size=20)
    s0 = np.array([0.0, 0.0, 0.2, 0.0])
    sim = mujoco_trajectory(CartPole(cfg, TaskConfig(name="swingup")), s0, forces)
    ode = integrate_zoh(s0, np.clip(forces, -cfg.max_force, cfg.max_force), cfg)
    assert np.max(np.abs(sim - ode)) < 1e-4


def test_tip_matches_mujoco_kinematics() -> None:
    robot = CartPole(CartPoleConfig(), TaskConfig(name="swingup"))
    robot.reset(np.random.default_rng(3))
    for u in (10.0, -10.0, 3.0, 7.0):
        robot.step(np.array([u]))
        x, _, th, _ = robot.state
        expected = np.array([x + robot.pole_length * math.sin(th), -robot.pole_length * math.cos(th)])
        np.testing.assert_allclose(robot.tip_position(), expected, atol=1e-12)
