"""The start and cost builders read the robot cards: the card-built cost equals the closed-form one.

The cart-pole's tip and the arm's hand are linear maps of trig features written on their cards
(pilco-matlab's ``lossSat`` data); :func:`workers.robot_models.saturating_cost` turns them into the torch
cost, which must equal :func:`~workers.algorithms.costs.cartpole_cost` / ``arm_reach_cost`` and the task's
own NumPy cost on random states and Gaussians.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from robots.arm.robot import Arm
from robots.cards import card_for
from robots.cartpole.robot import CartPole
from schemas.errors import SpecError
from schemas.gpmpc import GPMPCConfig, GPMPCPolicySpec
from schemas.robots import ArmConfig, BipedConfig, CartPoleConfig
from schemas.specs import TaskConfig
from workers.algorithms.costs import QuadraticCost, SaturatingCost, arm_reach_cost, cartpole_cost
from workers.robot_models import (
    initial,
    model_problem,
    model_robots,
    planning_cost,
    quadratic_cost,
    saturating_cost,
    wall_constraints,
)

DT = torch.float64


def random_states(n: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 4, generator=gen, dtype=DT) - 0.5) * torch.tensor([4.0, 6.0, 4 * math.pi, 10.0], dtype=DT)


def random_gaussian(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    m = torch.randn(4, generator=gen, dtype=DT)
    a = 0.3 * torch.randn(4, 4, generator=gen, dtype=DT)
    return m, a @ a.T + 1e-3 * torch.eye(4, dtype=DT)


@pytest.mark.parametrize(("length", "width", "task"), [(0.6, 0.25, "swingup"), (1.1, 0.4, "balance")])
def test_the_cartpole_card_cost_is_the_closed_form_cost(length: float, width: float, task: str) -> None:
    config = CartPoleConfig(pole_length=length)
    card_cost, closed = saturating_cost(card_for(config), task, width), cartpole_cost(length, width)
    x = random_states(500, 1)
    torch.testing.assert_close(card_cost(x), closed(x), rtol=0, atol=1e-14)
    robot = CartPole(config, TaskConfig(name=task, cost_width=width))
    np.testing.assert_allclose(card_cost(x).numpy(), [robot.cost(s) for s in x.numpy()], rtol=0, atol=1e-12)
    for seed in range(5):
        m, s = random_gaussian(seed)
        torch.testing.assert_close(card_cost.expected(m, s), closed.expected(m, s), rtol=0, atol=1e-14)


@pytest.mark.parametrize(("links", "target"), [((0.5, 0.5), (0.6, 0.4)), ((0.6, 0.4), (0.2, 0.7))])
def test_the_arm_card_cost_is_the_closed_form_cost(links: tuple[float, float], target: tuple[float, float]) -> None:
    config = ArmConfig(link_lengths=links, target=target, joint_limit=3.0)
    card_cost, closed = saturating_cost(card_for(config), "reach", 0.3), arm_reach_cost(links, target, 0.3)
    x = random_states(500, 2)
    torch.testing.assert_close(card_cost(x), closed(x), rtol=0, atol=1e-14)
    robot = Arm(config, TaskConfig(name="reach", cost_width=0.3))
    np.testing.assert_allclose(card_cost(x).numpy(), [robot.cost(s) for s in x.numpy()], rtol=0, atol=1e-12)
    for seed in range(5):
        m, s = random_gaussian(seed)
        torch.testing.assert_close(card_cost.expected(m, s), closed.expected(m, s), rtol=0, atol=1e-14)


@pytest.mark.parametrize(("config", "task"), [(CartPoleConfig(), "swingup"), (CartPoleConfig(), "balance"),
                                               (ArmConfig(), "reach")])
def test_the_card_start_is_the_task_start(config: CartPoleConfig | ArmConfig, task: str) -> None:
    cls = CartPole if isinstance(config, CartPoleConfig) else Arm
    robot = cls(config, TaskConfig(name=task))  # type: ignore[arg-type]
    m0, s0 = initial(card_for(config), task)
    t = robot.task
    np.testing.assert_array_equal(m0.numpy(), t.initial_mean)  # type: ignore[attr-defined]
    np.testing.assert_array_equal(s0.numpy(), np.diag(t.initial_std ** 2))  # type: ignore[attr-defined]


def test_the_wall_is_the_card_wall_and_the_biped_has_no_model() -> None:
    card = card_for(CartPoleConfig())
    (left,) = wall_constraints(card, TaskConfig(name="swingup", wall_x=-0.7))
    (right,) = wall_constraints(card, TaskConfig(name="swingup", wall_x=0.5))
    assert (left.coeffs, left.upper) == ([-1.0, 0.0, 0.0, 0.0], 0.7)  # x >= -0.7
    assert (right.coeffs, right.upper) == ([1.0, 0.0, 0.0, 0.0], 0.5)  # x <= 0.5
    assert wall_constraints(card, TaskConfig(name="swingup")) == []
    assert {"arm", "cartpole"} <= set(model_robots()) and "biped" not in model_robots()
    assert model_problem(card, "swingup", "pilco") is None
    assert model_problem(card_for(BipedConfig()), "walk", "pilco") == (
        "pilco plans on a cost model; task 'walk' of biped has none (its trials are scored by the task's own score): "
        "use bo or random, which need only a trial's return")


@pytest.mark.parametrize("config", [CartPoleConfig(pole_length=0.5), ArmConfig()])
def test_the_quadratic_cost_is_the_saturating_costs_expansion_at_the_target(config: CartPoleConfig | ArmConfig) -> None:
    card = card_for(config)
    task = card.task_names[0]
    sat, quad = saturating_cost(card, task, 0.25), quadratic_cost(card, task, 0.25)
    # q = |y - target|^2 / (2 w^2) everywhere; the saturating cost is 1 - exp(-q), so the two agree to O(q^2)
    x = random_states(300, 3)
    q = quad(x)
    torch.testing.assert_close(sat(x), 1.0 - torch.exp(-q), rtol=0, atol=1e-13)
    up = torch.tensor([0.0, 0.0, math.pi, 0.0], dtype=DT) if isinstance(config, CartPoleConfig) else None
    if up is not None:
        small = up + 1e-3 * torch.randn(20, 4, generator=torch.Generator().manual_seed(4), dtype=DT)
        gap, qs = quad(small) - sat(small), quad(small)  # q - (1 - exp(-q)) lies in [0, q^2 / 2]
        assert bool((gap >= -1e-16).all()) and bool((gap <= 0.5 * qs**2 + 1e-16).all()) and float(qs.max()) < 1e-3
        assert float(quad(up)) == pytest.approx(0.0, abs=1e-30)
    assert isinstance(planning_cost(card, task, "quadratic", 0.25), QuadraticCost)
    assert isinstance(planning_cost(card, task, "saturating", 0.25), SaturatingCost)
    with pytest.raises(SpecError, match="unknown GP-MPC cost 'linear'"):
        planning_cost(card, task, "linear", 0.25)


def test_the_gpmpc_cost_field_defaults_to_saturating_and_a_stored_spec_without_it_validates() -> None:
    assert GPMPCConfig().cost == "saturating" and GPMPCConfig(cost="quadratic").cost == "quadratic"
    stored = {"kind": "gpmpc", "model": {"iteration": 0, "sha256": "0" * 64, "size": 1}, "horizon": 15,
              "cost_width": 0.25}
    assert GPMPCPolicySpec.model_validate(stored).cost == "saturating"
    assert GPMPCPolicySpec.model_validate({**stored, "cost": "quadratic"}).cost == "quadratic"
    with pytest.raises(ValueError, match="saturating"):
        GPMPCPolicySpec.model_validate({**stored, "cost": "linear"})
