"""The model travels with the spec: robot.model read into robot.xml relative to the spec, refusals one line each."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from robots.cards import load_spec, parse_spec, spec_from_data
from robots.user.loading import COMPLETERS, complete_robot, preflight
from schemas.errors import SpecError
from schemas.specs import parse_spec as schema_parse_spec
from schemas.user_robots import DEFAULT_MJCF, MAX_MJCF_CHARS, MjcfRobotConfig, sha256_text

SPEC = """name: own
robot:
  name: mjcf
  model: {model}
  joints: [hinge]
  actuators: [{{name: motor}}]
task: {{name: swingup, duration_s: 1.0}}
algorithm: {{kind: random, bounds: [[-1, 1], [-1, 1]]}}
budget: {{max_trials: 2}}
"""


def write(folder: Path, model: str = "models/pendulum.xml", text: str = DEFAULT_MJCF) -> Path:
    (folder / model).parent.mkdir(parents=True, exist_ok=True)
    (folder / model).write_text(text, encoding="utf-8")
    spec = folder / "spec.yaml"
    spec.write_text(SPEC.format(model=model), encoding="utf-8")
    return spec


def refusal(call: object) -> list[str]:
    with pytest.raises(SpecError) as e:
        call()  # type: ignore[operator]
    lines = str(e.value).splitlines()
    assert lines[0] == "invalid experiment spec:", lines
    return lines[1:]


def test_the_file_is_read_relative_to_the_spec_and_model_stays_as_written(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    text = DEFAULT_MJCF.replace('damping="0.05"', 'damping="0.07"')
    spec_file = write(tmp_path / "lab", text=text)
    monkeypatch.chdir(tmp_path)  # not the spec's folder
    spec = load_spec(spec_file)
    assert isinstance(spec.robot, MjcfRobotConfig)
    assert spec.robot.model == "models/pendulum.xml" and spec.robot.xml == text
    assert spec.robot.sha256 == sha256_text(text)
    # Text and data: relative to the current directory, or to the base given.
    monkeypatch.chdir(tmp_path / "lab")
    assert parse_spec(spec_file.read_text()).robot == spec.robot
    assert parse_spec(spec_file.read_text(), tmp_path / "lab").robot == spec.robot
    # An absolute path works from anywhere; a spec that already carries xml is not read again.
    absolute = SPEC.format(model=tmp_path / "lab" / "models" / "pendulum.xml")
    monkeypatch.chdir(tmp_path)
    assert parse_spec(absolute).robot.xml == text  # type: ignore[union-attr]
    carried = spec.model_dump(mode="json")
    os.remove(tmp_path / "lab" / "models" / "pendulum.xml")
    assert spec_from_data(carried) == spec  # what a job or a re-submit holds: the text, not the file


def test_a_missing_file_is_refused_with_the_path_it_was_looked_for_at(tmp_path: Path) -> None:
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.format(model="robots/arm.xml"), encoding="utf-8")
    assert refusal(lambda: load_spec(spec)) == [
        f"robot.model: no MJCF file at {(tmp_path / 'robots' / 'arm.xml').resolve()} (model: 'robots/arm.xml', "
        f"relative to {tmp_path.resolve()})"]
    (tmp_path / "robots" / "arm.xml").mkdir(parents=True)
    assert refusal(lambda: load_spec(spec)) == [f"robot.model: {(tmp_path / 'robots' / 'arm.xml').resolve()} is not "
                                                "a file"]


def test_an_oversize_model_is_refused_from_its_size(tmp_path: Path) -> None:
    spec = write(tmp_path)
    big = tmp_path / "models" / "pendulum.xml"
    with big.open("r+b") as f:  # sparse: the refusal must come from the size, not from reading it
        f.truncate(64 * MAX_MJCF_CHARS)
    assert refusal(lambda: load_spec(spec)) == [
        f"robot.model: {big.resolve()} has {64 * MAX_MJCF_CHARS} bytes; a model travels with the spec, at most "
        f"{MAX_MJCF_CHARS} bytes (inline no meshes; use primitive geoms)"]
    padded = DEFAULT_MJCF.replace("</mujoco>", "<!--" + "x" * MAX_MJCF_CHARS + "--></mujoco>")
    big.write_text(padded, encoding="utf-8")
    assert "bytes; a model travels with the spec" in refusal(lambda: load_spec(spec))[0]
    big.write_text(DEFAULT_MJCF.replace("</mujoco>", "<!--" + "x" * (MAX_MJCF_CHARS - len(DEFAULT_MJCF) - 10)
                                        + "--></mujoco>"), encoding="utf-8")
    assert load_spec(spec).robot.xml is not None  # type: ignore[union-attr]  # just under: accepted


def test_a_model_that_is_not_utf8_is_refused(tmp_path: Path) -> None:
    spec = write(tmp_path)
    (tmp_path / "models" / "pendulum.xml").write_bytes(DEFAULT_MJCF.encode("utf-8").replace(b"pole", b"p\xf6le"))
    (line,) = refusal(lambda: load_spec(spec))
    assert line.startswith(f"robot.model: {(tmp_path / 'models' / 'pendulum.xml').resolve()} is not UTF-8 text")


def test_names_that_do_not_match_the_model_one_line_each(tmp_path: Path) -> None:
    spec = write(tmp_path)
    text = spec.read_text().replace("joints: [hinge]", "joints: [hinge, elbow]").replace(
        "[{name: motor}]", "[{name: motor}, {name: wrist}]")
    spec.write_text(text, encoding="utf-8")
    assert refusal(lambda: load_spec(spec)) == [
        "robot.joints: the model has no joint 'elbow'; its joints: ['hinge']",
        "robot.actuators: the model has no actuator 'wrist'; its actuators: ['motor']",
    ]


def test_a_spec_not_loaded_through_gplab_is_refused_never_run_on_the_default_model(tmp_path: Path) -> None:
    spec = write(tmp_path).read_text()
    loose = schema_parse_spec(spec)  # the schema alone reads no file
    assert isinstance(loose.robot, MjcfRobotConfig) and loose.robot.xml is None
    from robots.cards import check_spec

    with pytest.raises(SpecError, match=r"robot.xml: the model's text is missing; load the spec with gplab"):
        check_spec(loose)


def test_one_completion_step_per_robot() -> None:
    assert set(COMPLETERS) >= {"mjcf", "gym"}
    data = {"robot": {"name": "cartpole"}, "name": "x"}
    assert complete_robot(data) is data and complete_robot("not a mapping") == "not a mapping"
    assert complete_robot({"robot": {"name": "mjcf"}}) == {"robot": {"name": "mjcf"}}  # the embedded pendulum


def test_preflight_builds_the_robot_where_mujoco_lives_and_says_why_not(tmp_path: Path) -> None:
    spec = load_spec(write(tmp_path))
    began, load = time.monotonic(), os.getloadavg()
    assert preflight(spec) is spec
    print(f"preflight of a good model: {time.monotonic() - began:.2f} s (load {load})")
    # The names fit (the card's check passes), but the motor drives a joint that is not there: MuJoCo's to say.
    write(tmp_path, text=DEFAULT_MJCF.replace('joint="hinge" ctrlrange', 'joint="nowhere" ctrlrange'))
    broken = load_spec(tmp_path / "spec.yaml")
    with pytest.raises(SpecError) as e:
        preflight(broken)
    head, line = str(e.value).splitlines()
    assert head == "invalid experiment spec:"
    assert line.startswith("robot.xml: MuJoCo cannot compile the model models/pendulum.xml: ") and "nowhere" in line
    # Each robot variant is built too, and a refusal of one names it.
    from robots.user.preflight import problems

    varied = broken.model_copy(update={"robot_variants": [{"dt": 0.02}]})
    assert [p.split(":")[0] for p in problems(varied)] == ["robot.xml", "robot_variants[0]"]
    cartpole = parse_spec("name: c\nrobot: {name: cartpole}\ntask: {name: balance}\n"
                          "algorithm: {kind: random, bounds: [[0,1],[0,1],[0,1],[0,1]]}\n")
    assert preflight(cartpole, timeout=0.0) is cartpole  # no child for a built-in robot
