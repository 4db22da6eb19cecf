"""The robot cards: data that round-trips through JSON and YAML, import-light, and the robot checks of a spec."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from robots.cards import card_for, check_spec, default_card, robot_names, spec_problems
from schemas.errors import SpecError
from schemas.robots import ArmConfig, CartPoleConfig, RobotCard
from schemas.specs import parse_spec

ROOT = Path(__file__).resolve().parents[2]
BASE = ("name: t\nrobot: {name: cartpole}\ntask: {name: balance}\n"
        "algorithm: {kind: random, bounds: [[0,1],[0,1],[0,1],[0,1]]}\n")


@pytest.mark.parametrize("name", ["cartpole", "arm", "biped"])
def test_a_card_is_data(name: str) -> None:
    card = default_card(name)
    assert RobotCard.model_validate_json(card.model_dump_json()) == card
    assert RobotCard.model_validate(yaml.safe_load(yaml.safe_dump(card.model_dump(mode="json")))) == card
    assert card.name == name and len(card.state_names) == card.state_dim and card.task_names


def test_cards_follow_the_config() -> None:
    long = card_for(CartPoleConfig(pole_length=1.2, max_force=5.0))
    assert long.task("swingup").cost is not None and long.task("swingup").cost.target == [0.0, 1.2]
    assert (long.action_low, long.action_high) == ((-5.0,), (5.0,))
    assert card_for(ArmConfig(dt=0.1)).task("reach").success.steps == 5  # type: ignore[union-attr]
    assert default_card("cartpole").index("theta") == 2 and default_card("cartpole").angle_indices == (2,)
    with pytest.raises(KeyError, match="no state 'y'"):
        default_card("cartpole").index("y")


ORCHESTRATOR = ("orchestrator.cli, orchestrator.client.sdk, orchestrator.launcher, orchestrator.telemetry.blueprint, "
                "orchestrator.server.daemon")


@pytest.mark.parametrize("modules", ["robots.cards", ORCHESTRATOR])
def test_the_cards_import_nothing_heavy(modules: str) -> None:
    code = (f"import sys, {modules}, robots.cards as c\n[c.default_card(n) for n in c.robot_names()]\n"
            "print(sorted({'mujoco', 'torch', 'gymnasium'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


@pytest.mark.parametrize(
    ("text", "line"),
    [
        (BASE.replace("{name: balance}", "{name: reach}"),
         "task.name: task 'reach' is not available on cartpole; expected one of ('swingup', 'balance')"),
        (BASE.replace("{name: balance}", "{name: balance, wall_x: -0.5}").replace("cartpole", "arm"),
         "task.wall_x: a wall on a track (robots with one: cartpole); arm has no track"),
        (BASE.replace("[[0,1],[0,1],[0,1],[0,1]]", "[[0,1]]"),
         "algorithm.bounds: algorithm.bounds has 1 entries; a linear policy on cartpole has 4 parameters"),
        (BASE.replace("kind: random,", "kind: random, policy: gait,"),
         "algorithm.policy: 'gait' needs the biped, not cartpole"),
        (BASE.replace("name: cartpole", "name: unicycle"),
         f"robot.name: unknown robot 'unicycle'; expected one of {robot_names()}"),
    ],
)
def test_spec_problems_one_line_per_field(text: str, line: str) -> None:
    spec = parse_spec(text)  # the schemas accept it: what depends on the robot is the card's to check
    assert line in spec_problems(spec)
    with pytest.raises(SpecError, match="invalid experiment spec"):
        check_spec(spec)


def test_the_gait_box_has_the_gait_parameters() -> None:
    biped = default_card("biped")
    gait = biped.policy("gait")
    assert gait is not None and len(gait.params) == len(gait.bounds) == 8
    assert spec_problems(parse_spec(
        "name: t\nrobot: {name: biped}\ntask: {name: walk}\nalgorithm: {kind: bo, policy: gait, bounds: "
        + str([list(b) for b in gait.bounds]) + "}\n")) == []
    assert set(robot_names()) >= {"cartpole", "arm", "biped"}
