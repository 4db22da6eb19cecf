"""`gplab demo` starts workers of the spec's robot and refuses a bad spec before starting anything."""

from __future__ import annotations

from pathlib import Path

import pytest

from orchestrator.cli import main
from orchestrator.launcher import Processes, demo_robots, parse_robots
from robots.cards import load_spec

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@pytest.mark.parametrize(("example", "robots"), [
    ("cartpole-pilco-swingup.yaml", "cartpole=2"),
    ("arm-pilco-reach.yaml", "arm=2"),
    ("biped-bo-gait.yaml", "biped=2"),  # batch_size 2
])
def test_demo_starts_workers_of_the_specs_robot(example: str, robots: str) -> None:
    spec = load_spec(EXAMPLES / example)
    assert demo_robots(spec) == robots
    assert parse_robots(robots) == [(spec.robot.name, int(robots.split("=")[1]))]


def test_demo_refuses_a_bad_spec_before_starting(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import orchestrator.launcher as launcher

    def never(*args: object) -> None:
        raise AssertionError("processes were started for a bad spec")

    monkeypatch.setattr(launcher, "start_all", never)
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nrobot: {name: arm, link_lengths: [0.5]}\n")
    with pytest.raises(SystemExit, match="link_lengths"):
        main(["demo", "--spec", str(bad), "--data-dir", str(tmp_path / "data")])
    with pytest.raises(SystemExit, match="cannot read spec"):
        main(["demo", "--spec", str(tmp_path / "missing.yaml"), "--data-dir", str(tmp_path / "data")])


def test_the_demo_keeps_its_childrens_logs_off_the_terminal(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    procs = Processes()
    procs.log_dir = tmp_path / "logs"
    p = procs.spawn("cartpole worker 0", ["platform"])  # any module that prints
    assert p.wait(30) == 0
    assert capfd.readouterr().out == ""  # nothing on this terminal
    assert "Linux" in (tmp_path / "logs" / "cartpole-worker-0.log").read_text()
    shown = Processes()  # `up`: the children share the terminal
    assert shown.spawn("learner 0", ["platform"]).wait(30) == 0
    assert "Linux" in capfd.readouterr().out
