"""The process shell: the shared flags and their environment defaults, the exit codes, the stop signals."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import pytest

from orchestrator.client.shell import ExitCode, Settings, StopSignals
from schemas import keys


def parser(*flags: str, **kw: object) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser()
    Settings.add_flags(ap, *flags, **kw)  # type: ignore[arg-type]
    return ap


ALL = ("connect", "lab", "data_dir", "rerun_url", "log_level")


def test_defaults_without_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in ("GPLAB_CONNECT", "GPLAB_LAB", "GPLAB_DATA", "GPLAB_RERUN_URL", "GPLAB_LOG"):
        monkeypatch.delenv(var, raising=False)
    s = Settings.from_args(parser(*ALL).parse_args([]))
    assert s == Settings(None, keys.DEFAULT_LAB, Path("data"), None, "INFO")
    assert s.endpoint() == keys.DEFAULT_ENDPOINT and s.live_url() is None
    assert Settings.from_args(parser("log_level", log_level="WARNING").parse_args([])).log_level == "WARNING"


def test_environment_defaults_and_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GPLAB_CONNECT", "tcp/10.0.0.1:7447")
    monkeypatch.setenv("GPLAB_LAB", "room")
    monkeypatch.setenv("GPLAB_DATA", "/srv/gplab")
    monkeypatch.setenv("GPLAB_RERUN_URL", "9000")
    monkeypatch.setenv("GPLAB_LOG", "DEBUG")
    s = Settings.from_args(parser(*ALL).parse_args([]))
    assert (s.connect, s.lab, s.data_dir, s.log_level) == (None, "room", Path("/srv/gplab"), "DEBUG")
    assert s.endpoint() == "tcp/10.0.0.1:7447"  # the bus reads GPLAB_CONNECT when it connects
    assert s.live_url() == "rerun+http://127.0.0.1:9000/proxy"
    given = Settings.from_args(parser(*ALL).parse_args(
        ["--connect", "tcp/h:1", "--lab", "x", "--data-dir", "d", "--rerun-url", "h:2", "--log-level", "info"]))
    assert given == Settings("tcp/h:1", "x", Path("d"), "h:2", "info") and given.endpoint() == "tcp/h:1"


def test_a_parser_without_a_flag_keeps_its_default_and_a_bad_url_is_refused() -> None:
    s = Settings.from_args(parser("rerun_url").parse_args(["--rerun-url", "ftp://x"]))
    assert s.lab == keys.DEFAULT_LAB and s.data_dir == Path("data")
    with pytest.raises(ValueError, match="rerun"):
        s.live_url()


def test_exit_codes_keep_their_documented_values() -> None:
    assert [int(c) for c in ExitCode] == [0, 1, 2, 3, 130]
    assert ExitCode.REFUSED == 2 and ExitCode.UNAVAILABLE == 3


def test_stop_signals_see_a_vanished_launcher(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("GPLAB_PARENT_PID", raising=False)
    assert not StopSignals().requested()
    monkeypatch.setenv("GPLAB_PARENT_PID", str(os.getppid()))
    assert not StopSignals().requested()
    monkeypatch.setenv("GPLAB_PARENT_PID", str(os.getppid() + 100000))
    stopped: list[bool] = []
    signals = StopSignals(lambda: stopped.append(True))
    assert signals.requested()
    signals._handler(15, None)
    assert stopped == [True]
