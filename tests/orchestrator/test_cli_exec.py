"""The CLI hands worker/learner/replay/report to their modules with every option untouched; `view`."""

from __future__ import annotations

from pathlib import Path

import pytest

from orchestrator.cli import exec_target, main, view_command


def test_exec_commands_keep_their_options() -> None:
    assert exec_target(["worker", "--robot", "cartpole", "--help"]) == (
        "workers.sim", ["--robot", "cartpole", "--help"])
    assert exec_target(["--log-level", "DEBUG", "replay", "t.mcap"]) == (
        "workers.monitoring.replay", ["t.mcap", "--log-level", "DEBUG"])
    assert exec_target(["--log-level=INFO", "report", "ID"]) == (
        "workers.monitoring.report", ["ID", "--log-level=INFO"])
    assert exec_target(["learner"]) == ("workers.learner", [])
    assert exec_target(["status"]) is None and exec_target([]) is None


def test_view_without_a_display_prints_the_command(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    d = tmp_path / "experiments" / "e-1" / "rerun"
    d.mkdir(parents=True)
    for name in ("worker-w1.rrd", "orchestrator.rrd"):
        (d / name).write_bytes(b"")
    cmd = view_command(tmp_path, "e-1")
    assert cmd[0].endswith("rerun") and cmd[1:] == [str(d / "orchestrator.rrd"), str(d / "worker-w1.rrd")]
    assert main(["view", "e-1", "--data-dir", str(tmp_path)]) == 0
    out = capsys.readouterr()
    assert "no display" in out.err and out.out.strip().endswith("worker-w1.rrd")
    assert main(["view", "e-2", "--data-dir", str(tmp_path)]) == 2
