"""Monitoring end to end: real processes pointed at unreachable viewers still finish and save .rrd files;
``gplab report`` / ``view`` / ``replay`` on the result; ``gplab up --viewer`` starts and stops its hub."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from orchestrator.client.sdk import Lab
from orchestrator.launcher import start_hub, stop_group
from orchestrator.telemetry.blueprint import SIM_TIME, TRIAL, default_blueprint
from orchestrator.telemetry.monitor import recording_files
from robots.cards import spec_from_data
from tests.helpers.blueprint_check import empty_views, view_count
from tests.helpers.ports import free_port
from tests.helpers.procs import ROOT, ProcGroup, wait_ready
from tests.helpers.rrd import read_rows, recording_ids, scalars

pytestmark = pytest.mark.integration

SPEC = {"name": "mon", "robot": {"name": "cartpole"}, "task": {"name": "balance", "duration_s": 1.0},
        "algorithm": {"kind": "bo", "bounds": [[0, 10], [0, 10], [-80, 0], [-20, 0]], "initial_trials": 2,
                      "batch_size": 2, "num_restarts": 2, "raw_samples": 32},
        "budget": {"max_trials": 4}, "seed": 3}


def gplab(*args: str, env: dict[str, str] | None = None, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "orchestrator", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env)


@pytest.fixture
def hung_viewer() -> Iterator[str]:
    """Accepts TCP connections (kernel backlog) and never answers."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        yield f"rerun+http://127.0.0.1:{s.getsockname()[1]}/proxy"


def test_unreachable_viewers_never_stop_the_lab(tmp_path: Path, endpoint: str, group: ProcGroup,
                                                hung_viewer: str) -> None:
    dead = ["--rerun-url", f"rerun+http://127.0.0.1:{free_port()}/proxy"]  # nothing listens there
    data = tmp_path / "data"
    group.orchestrator(endpoint, data, extra=dead)
    wait_ready(endpoint)
    group.worker(endpoint, "w1", extra=["--rerun-url", hung_viewer])
    group.worker(endpoint, "w2", extra=dead)
    group.learner(endpoint, extra=dead)
    with Lab.connect(endpoint) as lab:
        exp = lab.submit(spec_from_data(SPEC))
        final = exp.wait(timeout=120)
        assert final.state == "done", group.logs()
        trials = exp.trials()

    # report: plots from the SDK whose data match the database
    out = tmp_path / "report"
    r = gplab("report", exp.id, "--out", str(out), "--connect", endpoint)
    assert r.returncode == 0, r.stderr
    for name in ("cost.png", "best_so_far.png", "bo_slices.png", "summary.md"):
        assert (out / name).stat().st_size > 0, name
    plotted = json.loads((out / "report.json").read_text())
    cost = next(line for line in plotted["cost"] if line["label"] == "total cost")
    assert cost["x"] == [t.index for t in trials] and cost["y"] == [t.result.total_cost for t in trials if t.result]

    # view: no display here, so it prints the viewer command with every saved part
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = gplab("view", exp.id, "--data-dir", str(data), env=env)
    assert r.returncode == 0 and "no display" in r.stderr
    assert "orchestrator.rrd" in r.stdout and "worker-w1.rrd" in r.stdout and "learner.rrd" in r.stdout

    # every process stops promptly although its viewer never answered
    t0 = time.monotonic()
    group.close()
    assert time.monotonic() - t0 < 15
    assert all(p.returncode == 0 for p in group.procs), [p.returncode for p in group.procs]

    files = recording_files(data, exp.id)
    assert {f.name for f in files} == {"orchestrator.rrd", "worker-w1.rrd", "worker-w2.rrd", "learner.rrd"}
    assert all(recording_ids(f) == [("gplab", exp.id)] for f in files)
    rows = read_rows(*files)
    assert scalars(rows["/trials/cost"], "trial") == [(t.index, t.result.total_cost) for t in trials if t.result]
    for t in trials:
        assert f"/state/theta/trial_{t.index:04d}_actual" in rows
    assert "/world/robot/cart" in rows and "/learner/diagnostics/mll" in rows and "/bo/slice/p0/mean" in rows
    # the default layout against the real recording: no view opens empty on sim_time; on the trial timeline
    # the per-step views are empty (their x axis is sim_time), which is why the layout opens on sim_time
    layout = default_blueprint(spec_from_data(SPEC))
    assert empty_views(layout, rows, SIM_TIME) == []
    assert 0 < len(empty_views(layout, rows, "log_time")) < view_count(layout)
    assert TRIAL in {t for r in rows["/events"] for t in r.times}

    # replay a recorded trial into its own file: same entities as the live stream of that trial
    assert trials[1].mcap_path is not None
    r = gplab("replay", trials[1].mcap_path, "--out", str(tmp_path / "replay.rrd"))
    assert r.returncode == 0, r.stderr
    rep = read_rows(tmp_path / "replay.rrd")
    assert scalars(rep["/step_cost/trial_0001"], "sim_time") == scalars(rows["/step_cost/trial_0001"], "sim_time")


def test_hub_starts_and_stops_with_its_process_group() -> None:
    proc, url = start_hub(free_port())
    assert url.startswith("rerun+http://127.0.0.1:") and url.endswith("/proxy")
    stop_group(proc, grace_s=8.0)
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)  # the launcher script and the native server are both gone


def test_up_with_viewer_stops_its_hub(tmp_path: Path) -> None:
    endpoint, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    log = open(tmp_path / "up.log", "w")  # noqa: SIM115
    up = subprocess.Popen([sys.executable, "-m", "orchestrator", "up", "--robots", "cartpole=1", "--learners", "0",
                           "--listen", endpoint, "--data-dir", str(tmp_path / "data"), "--viewer",
                           "--viewer-port", str(port)], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                          env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        wait_ready(endpoint)
        with socket.create_connection(("127.0.0.1", port), timeout=2):
            pass  # the hub listens
        up.send_signal(signal.SIGINT)
        assert up.wait(60) == 0
        text = (tmp_path / "up.log").read_text()
        assert f"streaming live to rerun+http://127.0.0.1:{port}/proxy" in text and "stopped cleanly" in text
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
    finally:
        if up.poll() is None:
            up.kill()
