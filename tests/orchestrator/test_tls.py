"""Mutual TLS as documented in deploy/: a client with a lab certificate is served, one without is not."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from orchestrator.client.bus import call, client_config
from schemas import keys
from schemas.endpoints import STATUS
from schemas.errors import UnavailableError
from schemas.messages import StatusReply, StatusRequest
from tests.conftest import free_port
from tests.procs import ROOT, ProcGroup

pytestmark = pytest.mark.integration


def gplab_certs(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "orchestrator", "certs", *args], cwd=ROOT, check=True, capture_output=True)


def make_certs(d: Path) -> None:
    """The deploy guide's recipe (deploy/README.md, step 1), with the test's own directory."""
    gplab_certs("init", "--dir", str(d))
    gplab_certs("issue", "orchestrator", "--role", "orchestrator", "--dir", str(d), "--host", "localhost", "127.0.0.1")
    gplab_certs("issue", "worker", "--role", "worker", "--dir", str(d))


def templated(src: Path, dst: Path, certs: Path, endpoint: str, plain: str | None = None) -> Path:
    """A shipped config with the test's certificates and endpoints: the lab's TLS endpoint (the one peers
    dial and the one the orchestrator listens on) becomes ``endpoint``, its loopback one ``plain`` (a free
    port unless given): the shipped ports are never bound by a test."""
    text = src.read_text().replace("/etc/gplab/tls", str(certs)).replace("tls/orchestrator.lab:7448", endpoint)
    text = text.replace("tls/0.0.0.0:7448", endpoint)
    text = text.replace("tcp/127.0.0.1:7447", plain or f"tcp/127.0.0.1:{free_port()}")
    assert ":7447" not in text and ":7448" not in text, text
    dst.write_text(text)
    return dst


def test_mutual_tls_orchestrator(tmp_path: Path) -> None:
    certs = tmp_path / "certs"
    certs.mkdir()
    make_certs(certs)
    tls_ep = f"tls/localhost:{free_port()}"
    orch_conf = templated(ROOT / "deploy/zenoh/orchestrator-tls.json5", tmp_path / "o.json5", certs, tls_ep)
    worker_conf = templated(ROOT / "deploy/zenoh/worker-tls.json5", tmp_path / "w.json5", certs, tls_ep)
    g = ProcGroup(tmp_path / "logs")
    g.spawn("orch", "orchestrator", "orchestrator", "--zenoh-config", str(orch_conf), "--data-dir",
            str(tmp_path / "data"), "--listen", tls_ep)
    try:
        s = zenoh.open(client_config([tls_ep], wait_forever=True, config_file=str(worker_conf)))
        try:
            reply = None
            for _ in range(50):
                try:
                    reply = call(s, keys.DEFAULT_LAB, STATUS, StatusRequest(), timeout=2)
                    break
                except UnavailableError:
                    time.sleep(0.2)
            assert isinstance(reply, StatusReply), g.logs()
        finally:
            s.close()
        # without a client certificate the handshake is refused: no session opens
        conf = client_config([tls_ep])
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf)
    finally:
        g.close()
