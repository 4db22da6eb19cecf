"""``gplab router``: a room of workers behind a plain Zenoh router, plain on loopback and with mutual TLS."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from orchestrator.client.bus import call, client_config
from orchestrator.client.sdk import Lab
from schemas import keys
from schemas.endpoints import STATUS
from schemas.errors import UnavailableError
from schemas.messages import StatusReply, StatusRequest
from tests.helpers.ports import free_port
from tests.helpers.procs import ROOT, ProcGroup, wait_ready
from tests.helpers.specs import make_spec
from tests.helpers.tls import make_certs, templated

pytestmark = pytest.mark.integration


def status_through(session: zenoh.Session, timeout: float = 30.0) -> StatusReply:
    deadline = time.monotonic() + timeout
    while True:
        try:
            reply = call(session, keys.DEFAULT_LAB, STATUS, StatusRequest(), timeout=2)
            assert isinstance(reply, StatusReply)
            return reply
        except UnavailableError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def test_a_room_of_workers_behind_a_router(tmp_path: Path, group: ProcGroup) -> None:
    orch_ep, room_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    group.orchestrator(orch_ep, tmp_path / "data")
    wait_ready(orch_ep)
    router = group.spawn("router", "orchestrator", "router", "--listen", room_ep, "--connect", orch_ep)
    wait_ready(room_ep)  # the orchestrator answers through the router
    for k in range(2):  # the room: its workers know only the router
        group.worker(room_ep, f"room-w{k}")
    group.learner(orch_ep)
    with Lab.connect(room_ep) as lab:  # and so does the user here
        exp = lab.submit(make_spec(budget={"max_trials": 4}))
        final = exp.wait(timeout=90, poll_s=0.5)
        assert final.state == "done", group.logs()
        trials = exp.trials()
        assert len(trials) == 4 and all(t.state == "done" for t in trials)
        workers = {w.descriptor.worker_id for w in lab.workers() if w.descriptor.role == "sim"}
        assert workers == {"room-w0", "room-w1"}
    assert router.poll() is None


def test_the_router_with_mutual_tls(tmp_path: Path, group: ProcGroup) -> None:
    certs = tmp_path / "certs"
    certs.mkdir()
    make_certs(certs)
    subprocess.run([sys.executable, "-m", "orchestrator", "certs", "issue", "router", "--role", "router", "--dir",
                    str(certs), "--host", "localhost", "127.0.0.1"], cwd=ROOT, check=True, capture_output=True)
    orch_tls, room_tls = f"tls/localhost:{free_port()}", f"tls/localhost:{free_port()}"
    plain = f"tcp/127.0.0.1:{free_port()}"
    orch_conf = templated(ROOT / "deploy/zenoh/orchestrator-tls.json5", tmp_path / "o.json5", certs, orch_tls, plain)
    text = (ROOT / "deploy/zenoh/lab-router.json5").read_text().replace("/etc/gplab/tls", str(certs))
    (tmp_path / "r.json5").write_text(text.replace("tls/0.0.0.0:7448", room_tls).replace("tls/orchestrator.lab:7448",
                                                                                         orch_tls))
    worker_conf = templated(ROOT / "deploy/zenoh/worker-tls.json5", tmp_path / "w.json5", certs, room_tls)
    # the shipped unit's way: the file says what to listen on (loopback and TLS), no --listen
    group.spawn("orch", "orchestrator", "orchestrator", "--zenoh-config", str(orch_conf), "--data-dir",
                str(tmp_path / "data"))
    wait_ready(plain)
    router = group.spawn("router", "orchestrator", "router", "--zenoh-config", str(tmp_path / "r.json5"))
    s = zenoh.open(client_config([room_tls], wait_forever=True, config_file=str(worker_conf)))
    try:
        assert status_through(s).experiments == [], group.logs()
    finally:
        s.close()
    assert router.poll() is None, group.logs()


def test_the_router_refuses_an_open_bind_and_a_missing_upstream(tmp_path: Path) -> None:
    def run(*argv: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "orchestrator", "router", *argv], cwd=ROOT, capture_output=True,
                              text=True, timeout=60)

    r = run("--listen", f"tcp/0.0.0.0:{free_port()}", "--connect", "tcp/127.0.0.1:1")
    assert r.returncode == 2 and r.stderr.strip().startswith("gplab: refusing to listen on tcp/0.0.0.0:")
    r = run("--listen", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 2 and "connects to nothing" in r.stderr
