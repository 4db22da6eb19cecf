"""Mutual TLS as documented in deploy/: a client with a lab certificate is served, one without is not."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import zenoh

from orchestrator.client.bus import call, client_config
from schemas import keys
from schemas.endpoints import STATUS
from schemas.errors import UnavailableError
from schemas.messages import StatusReply, StatusRequest
from tests.helpers.ports import free_port
from tests.helpers.procs import ROOT, ProcGroup
from tests.helpers.tls import make_certs, templated

pytestmark = pytest.mark.integration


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
