"""A Gymnasium environment's facts read from it, and the environments a gym robot refuses, one line each."""

from __future__ import annotations

import gymnasium
import pytest

from robots.cards import parse_spec as load_checked
from robots.cards import spec_problems
from robots.user.cards import gym_card
from robots.user.gym_facts import check_env, complete_config, complete_robot_data, make_env
from schemas.errors import SpecError
from schemas.specs import parse_spec
from schemas.user_robots import GymActionDim, GymRobotConfig, GymStateDim
from tests.helpers.gym_envs import register_point


def refusal(config: GymRobotConfig) -> str:
    with pytest.raises(SpecError) as e:
        complete_config(config)
    return str(e.value)


def test_facts_filled_from_a_mujoco_environment() -> None:
    bare = GymRobotConfig(env_id="InvertedPendulum-v5")
    assert not bare.complete
    with pytest.raises(SpecError, match=r"robot\.states: the card of InvertedPendulum-v5 leaves out states, actions"):
        gym_card(bare)
    full = complete_config(bare)
    assert full.complete and [s.name for s in full.states or []] == ["obs_0", "obs_1", "obs_2", "obs_3"]
    assert full.actions == [GymActionDim(name="action", low=-3.0, high=3.0)]
    env = gymnasium.make("InvertedPendulum-v5")
    assert full.dt == pytest.approx(env.unwrapped.dt) == pytest.approx(0.04)  # frame_skip 2 x timestep 0.02
    card = gym_card(full)
    assert card.state_dim == 4 and card.action_low == (-3.0,) and card.dt == pytest.approx(0.04)


def test_given_facts_are_kept_and_checked() -> None:
    names = [GymStateDim(name=n) for n in ("cart", "pole", "cart_dot", "pole_dot")]
    full = complete_config(GymRobotConfig(env_id="InvertedPendulum-v5", states=names, dt=0.04))
    assert [s.name for s in full.states or []] == ["cart", "pole", "cart_dot", "pole_dot"]
    line = refusal(GymRobotConfig(env_id="InvertedPendulum-v5", states=names[:3]))
    assert line == "robot.states: 3 names given; InvertedPendulum-v5's observation has 4 dimensions"
    wide = [GymActionDim(name="a", low=-1, high=1), GymActionDim(name="b", low=-1, high=1)]
    assert "robot.actions: 2 actions given; InvertedPendulum-v5's action space has 1 dimensions" in refusal(
        GymRobotConfig(env_id="InvertedPendulum-v5", actions=wide))
    assert complete_config(GymRobotConfig()) == GymRobotConfig()  # Pendulum-v1's facts are the env's


def test_a_non_box_environment_is_refused() -> None:
    assert refusal(GymRobotConfig(env_id="CartPole-v1")) == (
        "robot.env_id: CartPole-v1's action space is Discrete (Discrete(2)); a gym robot takes Box observation and "
        "action spaces")
    lines = refusal(GymRobotConfig(env_id="FrozenLake-v1")).splitlines()
    assert [ln.split(" space is ")[0] for ln in lines] == [
        "robot.env_id: FrozenLake-v1's observation", "robot.env_id: FrozenLake-v1's action"]
    assert check_env("CartPole-v1", {}) is not None and "Discrete" in str(check_env("CartPole-v1", {}))
    assert check_env("Pendulum-v1", {}) is None and check_env("InvertedPendulum-v5", {}) is None


def test_an_environment_that_cannot_be_made_is_refused_with_the_reason() -> None:
    line = refusal(GymRobotConfig(env_id="NoSuchEnv-v0"))
    assert line.startswith("robot.env_id: cannot make NoSuchEnv-v0: ") and "doesn't exist" in line
    line = refusal(GymRobotConfig(env_id="no_such_module_gplab:Thing-v0"))
    assert line.startswith("robot.env_id: cannot make no_such_module_gplab:Thing-v0: ModuleNotFoundError: ")
    assert "no_such_module_gplab" in line
    if "gplab-test/Missing-v0" not in gymnasium.registry:  # registered, but its module is not installed
        gymnasium.register(id="gplab-test/Missing-v0", entry_point="no_such_module_gplab.envs:Env")
    assert check_env("gplab-test/Missing-v0", {}) == (
        "robot.env_id: cannot make gplab-test/Missing-v0: ModuleNotFoundError: No module named 'no_such_module_gplab'")
    assert refusal(GymRobotConfig(env_id="Pendulum-v1", kwargs={"no_such_arg": 1})).startswith(
        "robot.kwargs: cannot make Pendulum-v1 with kwargs ['no_such_arg']: ")
    with pytest.raises(SpecError, match=r"robot\.env_id: cannot make NoSuchEnv-v0"):
        make_env("NoSuchEnv-v0")


def test_infinite_bounds_and_no_control_period_ask_the_card() -> None:
    env_id = register_point("unbounded", unbounded=True, no_dt=True)
    lines = refusal(GymRobotConfig(env_id=env_id)).splitlines()
    assert lines[0].startswith(f"robot.actions: {env_id}'s action space has infinite bounds")
    assert lines[0].endswith("give each action's low and high in the card")
    assert lines[1] == (f"robot.dt: {env_id} tells no control period (no env.unwrapped.dt, no render_fps); give dt "
                        "(seconds per step) in the card")
    given = [GymActionDim(name="ux", low=-2, high=2), GymActionDim(name="uy", low=-2, high=2)]
    full = complete_config(GymRobotConfig(env_id=env_id, actions=given, dt=0.05))
    assert full.actions == given and full.dt == 0.05
    assert complete_config(GymRobotConfig(env_id=register_point("bounded"))).dt == pytest.approx(1 / 20)


def test_a_gaussian_start_is_refused_on_a_gym_card() -> None:
    spec = parse_spec("name: g\nrobot: {name: gym, tasks: [{name: up, start: {std: {theta_dot: 0.1}}, "
                      "target: {cos_theta: 1}}]}\ntask: {name: up}\n"
                      "algorithm: {kind: random, bounds: [[-1, 1], [-1, 1], [-1, 1]]}\n")
    assert spec_problems(spec) == ["robot.tasks.up.start: a gym robot starts from its environment's reset; write "
                                   "start: reset (or leave start out)"]
    card = gym_card(GymRobotConfig.model_validate({"tasks": [{"name": "up", "target": {"cos_theta": 1}}]}))
    start = card.task("up").start  # left out: the environment's reset, planned from its moment fit
    assert start is not None and start.std["theta_dot"] == pytest.approx((1 / 3) ** 0.5)
    bare = GymRobotConfig.model_validate({"env_id": "Pendulum-v1", "states": [{"name": "c"}, {"name": "s"},
                                          {"name": "w"}], "actions": [{"name": "u", "low": -2, "high": 2}], "dt": 0.05})
    assert gym_card(bare).task("task").start is None  # no fit (a spec not loaded by gplab): fitted from trials


def test_a_spec_section_is_completed_from_its_environment() -> None:
    raw = {"name": "gym", "env_id": "InvertedPendulum-v5", "tasks": [{"name": "task", "start": "reset",
                                                                      "cost": "reward"}]}
    done = complete_robot_data(raw)
    assert done["states"] == [{"name": f"obs_{i}", "angle": False} for i in range(4)]
    assert done["actions"] == [{"name": "action", "low": -3.0, "high": 3.0}]
    assert done["dt"] == pytest.approx(0.04) and done["frames"] is False and done["tasks"] == raw["tasks"]
    assert GymRobotConfig.model_validate(done).complete
    assert complete_robot_data(done) is done  # complete: the environment is not made again
    assert complete_robot_data({"name": "gym"}) == {"name": "gym"}  # Pendulum-v1: the schema has its facts
    point = complete_robot_data({"name": "gym", "env_id": register_point("drawn")})
    assert point["frames"] is True  # not MuJoCo's, draws rgb_array frames
    with pytest.raises(SpecError, match="Discrete"):
        complete_robot_data({"name": "gym", "env_id": "CartPole-v1"})
    bad = {"name": "gym", "env_id": "Pendulum-v1", "noise_std": -1}
    assert complete_robot_data(bad) is bad  # the schema refuses it, naming the field


def test_the_spec_loader_completes_a_gym_robot_and_refuses_one_it_cannot_make() -> None:
    text = ("name: g\nrobot: {name: gym, env_id: InvertedPendulum-v5}\ntask: {name: task}\n"
            "algorithm: {kind: random, bounds: [[-1, 1], [-1, 1], [-1, 1], [-1, 1]]}\n")
    spec = load_checked(text)
    robot = spec.robot
    assert isinstance(robot, GymRobotConfig) and robot.complete and robot.frames is False
    assert [s.name for s in robot.states or []] == ["obs_0", "obs_1", "obs_2", "obs_3"]
    with pytest.raises(SpecError) as e:
        load_checked(text.replace("InvertedPendulum-v5", "CartPole-v1"))
    assert str(e.value).splitlines() == ["invalid experiment spec:", "robot.env_id: CartPole-v1's action space is "
                                         "Discrete (Discrete(2)); a gym robot takes Box observation and action spaces"]
