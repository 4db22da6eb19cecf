"""No open bind by accident: what a router listens on, and which endpoints are refused without TLS or a password."""

from __future__ import annotations

import logging
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from orchestrator.client.bus import OpenBindError, check_listen, listen_endpoints, open_binds
from schemas.keys import DEFAULT_ENDPOINT
from tests.helpers.ports import free_port

ROOT = Path(__file__).resolve().parents[3]
TLS_CONF = ROOT / "deploy" / "zenoh" / "orchestrator-tls.json5"


def test_listen_adds_to_the_config_files_endpoints() -> None:
    assert listen_endpoints(None) == [DEFAULT_ENDPOINT]  # Zenoh's own default (every address) is never inherited
    assert listen_endpoints(["tcp/127.0.0.1:9000"]) == ["tcp/127.0.0.1:9000"]
    both = listen_endpoints(["tcp/127.0.0.1:7447", "tcp/127.0.0.1:9000"], str(TLS_CONF))
    assert both == ["tcp/127.0.0.1:7447", "tls/0.0.0.0:7448", "tcp/127.0.0.1:9000"]  # deduplicated, file first
    assert listen_endpoints(None, str(TLS_CONF)) == ["tcp/127.0.0.1:7447", "tls/0.0.0.0:7448"]


def test_the_shipped_unit_opens_the_tls_port() -> None:
    unit = (ROOT / "deploy" / "systemd" / "gplab-orchestrator.service").read_text()
    (line,) = [ln for ln in unit.splitlines() if ln.startswith("ExecStart=")]
    argv = shlex.split(line.removeprefix("ExecStart="))
    listen = [argv[i + 1] for i, a in enumerate(argv) if a == "--listen"]
    conf = argv[argv.index("--zenoh-config") + 1]
    assert conf == "/etc/gplab/orchestrator-tls.json5"
    assert any(e.startswith("tls/") for e in listen_endpoints(listen, str(TLS_CONF)))  # the installed copy of it
    assert open_binds(listen_endpoints(listen, str(TLS_CONF)), str(TLS_CONF)) == []


@pytest.mark.parametrize("endpoint", [
    "tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/10.1.2.3:7447", "tcp/lab.example.org:7447", "udp/0.0.0.0:7447",
    "ws/192.168.1.5:8000", "tcp/0.0.0.0:7447#iface=eth0"])
def test_plain_endpoints_beyond_loopback_are_open(endpoint: str) -> None:
    assert open_binds([endpoint]) == [endpoint]
    with pytest.raises(OpenBindError, match=r"refusing to listen on .* without TLS or a password.*--insecure"):
        check_listen(["tcp/127.0.0.1:1", endpoint])


@pytest.mark.parametrize("endpoint", [
    "tcp/127.0.0.1:7447", "tcp/127.9.9.9:7447", "tcp/[::1]:7447", "tcp/localhost:7447", "tls/0.0.0.0:7448",
    "quic/[::]:7448", "unixsock-stream//tmp/gplab.sock", "TCP/LOCALHOST:1"])
def test_loopback_and_encrypted_endpoints_are_not(endpoint: str) -> None:
    assert open_binds([endpoint]) == []
    check_listen([endpoint])


def test_a_password_or_insecure_allows_a_plain_bind(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    conf = tmp_path / "auth.json5"
    conf.write_text('{ transport: { auth: { usrpwd: { user: "orch", password: "s3cret" } } } }')
    assert open_binds(["tcp/0.0.0.0:7447"], str(conf)) == []
    users = tmp_path / "users.txt"
    users.write_text("w1:pw1\n")
    dictionary = tmp_path / "dict.json5"
    dictionary.write_text(f'{{ transport: {{ auth: {{ usrpwd: {{ dictionary_file: "{users}" }} }} }} }}')
    assert open_binds(["tcp/0.0.0.0:7447"], str(dictionary)) == []
    tls_only = tmp_path / "tls.json5"
    tls_only.write_text('{ transport: { link: { tls: { enable_mtls: true } } } }')  # TLS settings, a plain endpoint
    assert open_binds(["tcp/0.0.0.0:7447"], str(tls_only)) == ["tcp/0.0.0.0:7447"]
    with caplog.at_level(logging.WARNING, logger="gplab.bus"):
        check_listen(["tcp/0.0.0.0:7447"], insecure=True)
    assert "--insecure: listening on tcp/0.0.0.0:7447" in caplog.text


def test_the_orchestrator_refuses_an_open_bind_with_exit_code_2(tmp_path: Path) -> None:
    data = tmp_path / "data"
    r = subprocess.run([sys.executable, "-m", "orchestrator", "orchestrator", "--listen", f"tcp/0.0.0.0:{free_port()}",
                        "--data-dir", str(data), "--no-rerun"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("gplab: refusing to listen on tcp/0.0.0.0:")
    assert not (data / "gplab.db").exists()  # refused before anything was opened
    up = subprocess.run([sys.executable, "-m", "orchestrator", "up", "--listen", "tcp/0.0.0.0:7447", "--data-dir",
                         str(data)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert up.returncode != 0 and "loopback only" in up.stderr
