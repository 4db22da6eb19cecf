"""Policy registry and the built-in random and linear policies."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robots.cartpole.robot import CartPole
from schemas.errors import SpecError
from schemas.robots import CartPoleConfig
from schemas.specs import LinearPolicySpec, RandomPolicySpec, TaskConfig
from workers.sim.policies import (
    LinearPolicy,
    Policy,
    build_policy,
    policy_kinds,
    register_policy,
    sin_squash,
    wrap_angle,
)


@pytest.fixture
def robot() -> CartPole:
    return CartPole(CartPoleConfig(max_force=10.0), TaskConfig(name="swingup"))


def test_random_policy_within_bounds_and_seeded(robot: CartPole) -> None:
    p = build_policy(RandomPolicySpec(), robot, np.random.default_rng(1))
    q = build_policy(RandomPolicySpec(), robot, np.random.default_rng(1))
    a = np.array([p.act(np.zeros(4), t) for t in range(500)])
    b = np.array([q.act(np.zeros(4), t) for t in range(500)])
    np.testing.assert_array_equal(a, b)
    assert a.shape == (500, 1)
    assert a.min() >= -10 and a.max() <= 10 and a.min() < -9 and a.max() > 9
    assert isinstance(p, Policy)


def test_wrap_angle() -> None:
    np.testing.assert_allclose(wrap_angle(np.array([0.0, math.pi, -math.pi, 3 * math.pi, 0.5 + 2 * math.pi])),
                               [0.0, math.pi, math.pi, math.pi, 0.5])
    x = np.random.default_rng(0).uniform(-20, 20, 1000)
    w = wrap_angle(x)
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(x), atol=1e-12)


def test_sin_squash() -> None:
    assert sin_squash(np.array(math.pi / 2)) == pytest.approx(1.0)
    z = np.linspace(-10, 10, 2001)
    assert np.all(np.abs(sin_squash(z)) <= 1.0 + 1e-12)
    # slope 9/8 + 3/8 = 1.5 at the origin
    assert sin_squash(np.array(1e-6)) / 1e-6 == pytest.approx(1.5, rel=1e-6)


def test_linear_target_reference_wraps_angle(robot: CartPole) -> None:
    spec = LinearPolicySpec(weights=[[1.0, 2.0, 3.0, 4.0]], bias=[0.5])
    p = build_policy(spec, robot, np.random.default_rng(0))
    s = np.array([0.1, 0.2, math.pi + 0.1, 0.3])
    assert p.act(s, 0)[0] == pytest.approx(0.1 + 0.4 + 0.3 + 1.2 + 0.5)
    # the same pose one turn later gives the same action
    s2 = s + np.array([0, 0, 2 * math.pi, 0])
    assert p.act(s2, 0)[0] == pytest.approx(p.act(s, 0)[0])
    # hanging just past the wrap point: the error is +-pi, not 2 pi
    assert isinstance(p, LinearPolicy)
    assert abs(p.error(np.array([0, 0, -0.01, 0]))[2]) <= math.pi


def test_linear_zero_reference_and_clip(robot: CartPole) -> None:
    spec = LinearPolicySpec(weights=[[0.0, 0.0, 1.0, 0.0]], reference="zero")
    p = build_policy(spec, robot, np.random.default_rng(0))
    assert p.act(np.array([0, 0, 2.0, 0]), 0)[0] == pytest.approx(2.0)
    assert p.act(np.array([0, 0, 50.0, 0]), 0)[0] == 10.0
    assert p.act(np.array([0, 0, -50.0, 0]), 0)[0] == -10.0


def test_linear_sin_saturation(robot: CartPole) -> None:
    spec = LinearPolicySpec(weights=[[0.0, 0.0, 0.0, 1.0]], reference="zero", saturation="sin")
    p = build_policy(spec, robot, np.random.default_rng(0))
    for z in (-3.0, -0.2, 0.0, 0.7, math.pi / 2, 12.0):
        expected = 10.0 * (9 * math.sin(z) + math.sin(3 * z)) / 8
        assert p.act(np.array([0, 0, 0, z]), 0)[0] == pytest.approx(expected)


def test_linear_shape_mismatch_refused(robot: CartPole) -> None:
    with pytest.raises(SpecError, match="1x4"):
        build_policy(LinearPolicySpec(weights=[[1.0, 2.0, 3.0]]), robot, np.random.default_rng(0))


def test_registry_is_open(robot: CartPole) -> None:
    assert {"random", "linear"} <= set(policy_kinds())

    class Constant:
        def __init__(self, value: float) -> None:
            self.value = value

        def act(self, state: np.ndarray, t: int) -> np.ndarray:
            return np.array([self.value])

    def factory(spec: dict, robot: CartPole, rng: np.random.Generator, context: object) -> Policy:
        return Constant(spec["value"])

    register_policy("constant-test", factory)
    register_policy("constant-test", factory)  # same factory again: fine
    p = build_policy({"kind": "constant-test", "value": 3.0}, robot, np.random.default_rng(0))
    assert p.act(np.zeros(4), 0)[0] == 3.0
    with pytest.raises(ValueError, match="already registered"):
        register_policy("constant-test", lambda s, r, g, c: Constant(0.0))
    register_policy("constant-test", lambda s, r, g, c: Constant(1.0), replace=True)
    assert build_policy({"kind": "constant-test"}, robot, np.random.default_rng(0)).act(np.zeros(4), 0)[0] == 1


def test_unknown_kind(robot: CartPole) -> None:
    with pytest.raises(SpecError, match="unknown policy kind"):
        build_policy({"kind": "nope"}, robot, np.random.default_rng(0))
