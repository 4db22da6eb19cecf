"""The ``gplab`` CLI against a real orchestrator, and ``gplab up`` shut down with Ctrl-C (SIGINT)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.helpers.ports import free_port
from tests.helpers.procs import ROOT, ProcGroup, gplab, wait_ready

pytestmark = pytest.mark.integration


@pytest.fixture
def stack(tmp_path: Path, endpoint: str) -> Iterator[str]:
    g = ProcGroup(tmp_path / "logs")
    g.orchestrator(endpoint, tmp_path / "data")
    wait_ready(endpoint)
    g.worker(endpoint, "w1")
    g.learner(endpoint)
    yield endpoint
    g.close()


def test_cli_submit_wait_status_trials_workers(stack: str, tmp_path: Path) -> None:
    spec = tmp_path / "spec.yaml"
    spec.write_text((ROOT / "examples" / "cartpole-random-balance.yaml").read_text()
                    .replace("max_trials: 20", "max_trials: 4").replace("duration_s: 3.0", "duration_s: 1.0"))
    r = gplab("submit", str(spec), "--wait", "--connect", stack)
    assert r.returncode == 0, r.stderr
    exp_id = r.stdout.splitlines()[0].strip()
    assert "4/4 done" in r.stdout and "trial budget" in r.stdout
    st = json.loads(gplab("status", exp_id, "--json", "--connect", stack).stdout)
    assert st[0]["experiment_id"] == exp_id and st[0]["state"] == "done" and st[0]["trials_done"] == 4
    trials = json.loads(gplab("trials", exp_id, "--json", "--connect", stack).stdout)
    assert [t["index"] for t in trials] == [0, 1, 2, 3]
    ws = json.loads(gplab("workers", "--json", "--connect", stack).stdout)
    assert {w["descriptor"]["worker_id"] for w in ws} == {"w1", "learner"}
    r = gplab("cancel", exp_id, "--connect", stack)
    assert r.returncode != 0 and "already done" in r.stderr


def test_cli_refusals_are_readable(stack: str, tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nrobot: {name: cartpole}\ntask: {name: fly}\nalgorithm: {kind: bo, bounds: [[0, 1]]}\n")
    r = gplab("submit", str(bad), "--connect", stack)
    assert r.returncode == 2 and "task.name" in r.stderr and "expected one of ('swingup', 'balance')" in r.stderr
    r = gplab("status", "no-such-0001-xyz", "--connect", stack)
    assert r.returncode == 2 and "no experiment" in r.stderr
    r = gplab("status", "--connect", f"tcp/127.0.0.1:{free_port()}", timeout=30)
    assert r.returncode == 3 and "orchestrator" in r.stderr


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-eo", "pid,ppid"], capture_output=True, text=True).stdout.split("\n")[1:]
    return [int(a) for a, b in (line.split() for line in out if line.strip()) if int(b) == pid]


def test_up_stops_cleanly_on_ctrl_c(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = open(tmp_path / "up.log", "w")  # noqa: SIM115
    up = subprocess.Popen([sys.executable, "-m", "orchestrator", "up", "--robots", "cartpole=2", "--listen", endpoint,
                           "--data-dir", str(tmp_path / "data")], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                          env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        wait_ready(endpoint)
        deadline = time.monotonic() + 30
        while len(_children(up.pid)) < 4 and time.monotonic() < deadline:
            time.sleep(0.2)
        kids = _children(up.pid)
        assert len(kids) == 4, (tmp_path / "up.log").read_text()  # orchestrator, 2 workers, learner
        up.send_signal(signal.SIGINT)
        assert up.wait(60) == 0
        for k in kids:
            assert not Path(f"/proc/{k}").exists() or "zombie" in Path(f"/proc/{k}/status").read_text().lower()
        text = (tmp_path / "up.log").read_text()
        assert "stopped cleanly" in text and "orchestrator stopped cleanly" in text
        import sqlite3

        db = sqlite3.connect(tmp_path / "data" / "gplab.db")
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        if up.poll() is None:
            up.kill()
