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
    "tcp/127.0.0.1:7447", "tcp/127.9.9.9:7447", "tcp/[::1]:7447", "tcp/localhost:7447", "tls/127.0.0.1:7448",
    "quic/[::1]:7448", "unixsock-stream//tmp/gplab.sock", "TCP/LOCALHOST:1"])
def test_loopback_endpoints_are_not(endpoint: str) -> None:
    assert open_binds([endpoint]) == []
    check_listen([endpoint])


TLS_BINDS = ["tls/0.0.0.0:7448", "quic/[::]:7448", "tls/10.1.2.3:7448", "TLS/lab.example.org:7448"]


@pytest.mark.parametrize("endpoint", TLS_BINDS)
def test_tls_beyond_loopback_without_client_certificates_is_open(endpoint: str, tmp_path: Path) -> None:
    """TLS encrypts, but without client certificates (mutual TLS against a CA) anyone may connect."""
    server_only = tmp_path / "server-only.json5"  # the server's certificate, no client authentication
    server_only.write_text('{ transport: { link: { tls: { root_ca_certificate: "/ca.pem", listen_certificate: '
                           '"/s.pem", listen_private_key: "/s-key.pem" } } } }')
    no_ca = tmp_path / "no-ca.json5"  # client certificates asked for, but no CA named to check them against
    no_ca.write_text('{ transport: { link: { tls: { enable_mtls: true, listen_certificate: "/s.pem" } } } }')
    off = tmp_path / "off.json5"
    off.write_text('{ transport: { link: { tls: { enable_mtls: false, root_ca_certificate: "/ca.pem" } } } }')
    for conf in (None, server_only, no_ca, off):
        assert open_binds([endpoint], None if conf is None else str(conf)) == [endpoint], conf
        with pytest.raises(OpenBindError, match=(
                r"refusing to listen on \S+ without client certificates or a password: TLS alone encrypts, it lets "
                r"anyone in.*[Aa]dd enable_mtls: true and root_ca_certificate \(the lab CA\) under transport/link/tls "
                r"of --zenoh-config \(as deploy/zenoh/orchestrator-tls.json5 does\), or a transport/auth/usrpwd "
                r"password, or --insecure on a network you trust")):
            check_listen([endpoint], None if conf is None else str(conf))
    for plain in ("tcp/0.0.0.0:7447", "tcp/127.0.0.1:7447"):
        with pytest.raises(OpenBindError) as e:
            check_listen([plain, endpoint], str(server_only))
        assert str(e.value).count(endpoint) == 1 and (plain in str(e.value)) is (plain == "tcp/0.0.0.0:7447")


@pytest.mark.parametrize("endpoint", TLS_BINDS)
def test_tls_beyond_loopback_with_client_certificates_or_a_password_is_not(endpoint: str, tmp_path: Path) -> None:
    mtls = tmp_path / "mtls.json5"  # what deploy/zenoh/*.json5 write
    mtls.write_text('{ transport: { link: { tls: { enable_mtls: true, root_ca_certificate: "/ca.pem" } } } }')
    password = tmp_path / "password.json5"
    password.write_text('{ transport: { auth: { usrpwd: { user: "orch", password: "s3cret" } } } }')
    for conf in (mtls, password, TLS_CONF, ROOT / "deploy" / "zenoh" / "lab-router.json5"):
        assert open_binds([endpoint], str(conf)) == [], conf
        check_listen([endpoint], str(conf))
    own = f"{endpoint}#root_ca_certificate_file=/ca.pem;enable_mtls=true"  # the endpoint's own TLS settings
    assert open_binds([own]) == []
    assert open_binds([f"{endpoint}#enable_mtls=false"], str(mtls)) == [f"{endpoint}#enable_mtls=false"]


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
        check_listen(["tcp/0.0.0.0:7447", "tls/0.0.0.0:7448"], insecure=True)
    assert "--insecure: listening on tcp/0.0.0.0:7447, tls/0.0.0.0:7448 with no client authentication" in caplog.text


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
