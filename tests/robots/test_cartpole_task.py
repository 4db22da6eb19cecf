"""Cart-pole model parameters and task logic: cost, success, initial distribution, horizon."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from robots.cartpole.model import GRAVITY, cartpole_mjcf
from robots.cartpole.robot import CartPole
from robots.cartpole.task import SUCCESS_RADIUS, SUCCESS_STEPS, UPRIGHT, CartPoleTask, tip_distance
from schemas.robots import CartPoleConfig
from schemas.specs import TaskConfig

L = 0.6
W = 0.25


def task(name: str = "swingup", **kw: float) -> CartPoleTask:
    return CartPoleTask(TaskConfig(name=name, **kw), pole_length=L, dt=0.1)  # type: ignore[arg-type]


def test_model_has_pilco_parameters() -> None:
    cfg = CartPoleConfig(cart_mass=0.7, pole_mass=0.3, pole_length=0.8, friction=0.2, max_force=7.0,
                         dt=0.05, substeps=5)
    m = mujoco.MjModel.from_xml_string(cartpole_mjcf(cfg))
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert m.opt.timestep == pytest.approx(0.01)
    np.testing.assert_allclose(m.opt.gravity, [0, 0, -GRAVITY])
    cart, pole = m.body("cart"), m.body("pole")
    assert cart.mass[0] == pytest.approx(0.7)
    assert pole.mass[0] == pytest.approx(0.3)
    np.testing.assert_allclose(pole.ipos, [0, 0, -0.4])  # centre of mass mid-rod
    # uniform rod: m l^2 / 12 about the centre of mass, i.e. m l^2 / 3 about the pivot
    assert pole.inertia[1] == pytest.approx(0.3 * 0.8**2 / 12)
    assert m.joint("slider").damping[0] == pytest.approx(0.2)
    assert m.joint("hinge").damping[0] == 0.0
    assert m.dof_frictionloss.tolist() == [0.0, 0.0] and m.dof_armature.tolist() == [0.0, 0.0]
    np.testing.assert_allclose(m.actuator_ctrlrange, [[-7.0, 7.0]])


def test_cost_values() -> None:
    t = task()
    assert t.cost(UPRIGHT) == pytest.approx(0.0, abs=1e-15)
    hanging = 1.0 - math.exp(-((2 * L) ** 2) / (2 * W**2))
    assert t.cost(np.zeros(4)) == pytest.approx(hanging)
    # a pure cart offset of 0.1 m with the pole upright: d = 0.1
    assert t.cost(np.array([0.1, 5.0, math.pi, -3.0])) == pytest.approx(1 - math.exp(-0.01 / (2 * W**2)))
    # a full turn is the same pose
    assert t.cost(np.array([0.0, 0.0, 3 * math.pi, 0.0])) == pytest.approx(0.0, abs=1e-12)
    # tip at (x + l sin th, -l cos th): th = pi/2 puts it at (l, 0), distance sqrt(2) l
    assert tip_distance(np.array([0.0, 0.0, math.pi / 2, 0.0]), L) == pytest.approx(math.sqrt(2) * L)
    # the width scales the cost
    assert task(cost_width=0.5).cost(np.zeros(4)) < t.cost(np.zeros(4))


def test_vectorised_cost_matches_scalar() -> None:
    t = task()
    states = np.random.default_rng(0).normal(size=(7, 4)) * 2
    np.testing.assert_allclose(t.costs(states), [t.cost(s) for s in states])


def near_upright(dist: float) -> np.ndarray:
    """A state whose tip is ``dist`` from the target (cart offset only)."""
    return np.array([dist, 0.0, math.pi, 0.0])


def test_success_needs_the_last_steps_within_radius() -> None:
    t = task()
    inside = np.array([near_upright(0.07)] * SUCCESS_STEPS)
    far = np.array([np.zeros(4)] * 20)
    assert t.success(np.concatenate([far, inside]))
    assert not t.success(np.concatenate([inside, far]))
    one_out = np.concatenate([far, inside])
    one_out[-3] = near_upright(0.09)
    assert not t.success(one_out)
    assert not t.success(inside[:-1])  # too short
    assert t.success(np.array([near_upright(SUCCESS_RADIUS - 1e-9)] * SUCCESS_STEPS))


def test_success_from_costs_agrees_with_states() -> None:
    t = task()
    rng = np.random.default_rng(5)
    for _ in range(50):
        d = rng.uniform(0.0, 0.12, size=12)
        states = np.array([near_upright(x) for x in d])
        assert t.success(t.costs(states)) == t.success(states)
    with pytest.raises(ValueError, match="history"):
        t.success(np.zeros((2, 2, 2)))


def test_initial_distributions() -> None:
    rng = np.random.default_rng(0)
    for name, mean, std in (("swingup", np.zeros(4), np.full(4, 0.1)),
                            ("balance", UPRIGHT, np.array([0.05, 0.05, 0.1, 0.1]))):
        t = task(name)
        draws = np.array([t.initial_state(rng) for _ in range(4000)])
        np.testing.assert_allclose(draws.mean(0), mean, atol=0.01)
        np.testing.assert_allclose(draws.std(0), std, rtol=0.05)
        np.testing.assert_array_equal(t.target, UPRIGHT)


@pytest.mark.parametrize(("duration", "dt", "steps"), [(3.0, 0.1, 30), (2.5, 0.1, 25), (1.0, 0.3, 3)])
def test_horizon_from_duration(duration: float, dt: float, steps: int) -> None:
    robot = CartPole(CartPoleConfig(dt=dt), TaskConfig(name="balance", duration_s=duration))
    assert robot.steps == steps


def test_unknown_task_refused() -> None:
    with pytest.raises(ValueError, match="not available"):
        CartPole(CartPoleConfig(), TaskConfig.model_construct(name="walk", duration_s=1.0, cost_width=0.25))
