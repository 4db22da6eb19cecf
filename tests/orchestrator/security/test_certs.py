"""``gplab certs``: the lab CA, one identity per role and host, and a real mutual-TLS Zenoh link with them."""

from __future__ import annotations

import datetime as dt
import grp
import ipaddress
import json
import os
import pwd
import stat
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TypeVar

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from orchestrator.security import certs
from orchestrator.security.certs import ROLES
from tests.helpers.ports import free_port
from tests.helpers.procs import ROOT

E = TypeVar("E", bound=x509.ExtensionType)


def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def load(p: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(p.read_bytes())


def attr(name: x509.Name, oid: x509.ObjectIdentifier) -> object:
    return name.get_attributes_for_oid(oid)[0].value


def ext(cert: x509.Certificate, cls: type[E]) -> x509.Extension[E]:
    return cert.extensions.get_extension_for_class(cls)


@pytest.fixture
def ca_dir(tmp_path: Path) -> Path:
    d = tmp_path / "tls"
    certs.init_ca(d)
    return d


# ---------------------------------------------------------------------------------------- the CA


def test_init_ca_files_modes_and_constraints(tmp_path: Path) -> None:
    d = tmp_path / "a" / "tls"
    ca_path = certs.init_ca(d, lab="lab-2", days=30)
    assert ca_path == d / "ca.pem"
    assert sorted(p.name for p in d.iterdir()) == ["ca-key.pem", "ca.pem"]  # no temporary file left
    assert mode(d / "ca.pem") == 0o644 and mode(d / "ca-key.pem") == 0o600
    ca = load(ca_path)
    assert attr(ca.subject, NameOID.ORGANIZATION_NAME) == "gplab lab-2"
    assert ca.issuer == ca.subject
    bc = ext(ca, x509.BasicConstraints)
    assert bc.critical and bc.value.ca and bc.value.path_length == 0
    ku = ext(ca, x509.KeyUsage).value
    assert ku.key_cert_sign and ku.crl_sign and not ku.digital_signature
    ski = ext(ca, x509.SubjectKeyIdentifier).value
    assert ski == x509.SubjectKeyIdentifier.from_public_key(ca.public_key())
    pub = ca.public_key()
    assert isinstance(pub, ec.EllipticCurvePublicKey) and pub.curve.name == "secp256r1"
    key = serialization.load_pem_private_key((d / "ca-key.pem").read_bytes(), None)
    assert isinstance(key, ec.EllipticCurvePrivateKey)
    lifetime = ca.not_valid_after_utc - ca.not_valid_before_utc
    assert dt.timedelta(days=30) <= lifetime <= dt.timedelta(days=30, minutes=6)
    assert certs.identity(ca_path.read_bytes()).lab == "lab-2"


def test_init_refuses_an_existing_ca_unless_forced(ca_dir: Path) -> None:
    before = (ca_dir / "ca-key.pem").read_bytes()
    with pytest.raises(FileExistsError, match="already has a lab CA"):
        certs.init_ca(ca_dir)
    assert (ca_dir / "ca-key.pem").read_bytes() == before
    (ca_dir / "ca-key.pem").unlink()  # a host that only holds ca.pem is refused too
    with pytest.raises(FileExistsError, match=r"ca\.pem exists"):
        certs.init_ca(ca_dir)
    certs.init_ca(ca_dir, force=True)
    assert (ca_dir / "ca-key.pem").read_bytes() != before
    assert mode(ca_dir / "ca-key.pem") == 0o600


# ---------------------------------------------------------------------------------------- leaves


@pytest.mark.parametrize("role", ROLES)
def test_issue_each_role(ca_dir: Path, role: str) -> None:
    name = f"{role}-1.lab"
    cert_path, key_path = certs.issue(ca_dir, name, role)
    assert (cert_path, key_path) == (ca_dir / f"{name}.pem", ca_dir / f"{name}-key.pem")
    assert mode(cert_path) == 0o644 and mode(key_path) == 0o600
    assert sorted(p.name for p in ca_dir.iterdir()) == sorted(["ca.pem", "ca-key.pem", cert_path.name, key_path.name])
    cert, ca = load(cert_path), load(ca_dir / "ca.pem")
    assert attr(cert.subject, NameOID.COMMON_NAME) == name
    assert attr(cert.subject, NameOID.ORGANIZATIONAL_UNIT_NAME) == role
    assert attr(cert.subject, NameOID.ORGANIZATION_NAME) == "gplab default"
    assert cert.issuer == ca.subject
    bc = ext(cert, x509.BasicConstraints)
    assert bc.critical and not bc.value.ca
    assert ext(cert, x509.KeyUsage).value.digital_signature
    eku = ext(cert, x509.ExtendedKeyUsage).value
    assert list(eku) == [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
    aki = ext(cert, x509.AuthorityKeyIdentifier).value
    assert aki.key_identifier == ext(ca, x509.SubjectKeyIdentifier).value.digest
    san = ext(cert, x509.SubjectAlternativeName).value
    dns = san.get_values_for_type(x509.DNSName)
    ips = san.get_values_for_type(x509.IPAddress)
    if role in ("orchestrator", "router"):
        assert (dns, ips) == ([name, "localhost"], [ipaddress.ip_address("127.0.0.1")])
    else:
        assert (dns, ips) == ([name], [])
    key = serialization.load_pem_private_key(key_path.read_bytes(), None)
    assert isinstance(key, ec.EllipticCurvePrivateKey) and key.curve.name == "secp256r1"
    spki = serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    assert key.public_key().public_bytes(*spki) == cert.public_key().public_bytes(*spki)

    ident = certs.verify(cert_path.read_bytes(), (ca_dir / "ca.pem").read_bytes())
    assert (ident.name, ident.role, ident.lab, ident.issuer) == (name, role, "default", "gplab default CA")
    assert ident == certs.identity(cert_path.read_bytes())
    assert ident.not_after == cert.not_valid_after_utc
    assert dt.timedelta(days=824) < ident.not_after - dt.datetime.now(dt.UTC) <= dt.timedelta(days=825)


def test_issue_hosts_make_the_san(ca_dir: Path) -> None:
    cert_path, _ = certs.issue(ca_dir, "orch", "orchestrator", hosts=["Orchestrator.Lab", "10.0.0.5", "[::1]",
                                                                        "10.0.0.5"])
    san = ext(load(cert_path), x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["orchestrator.lab"]
    assert san.get_values_for_type(x509.IPAddress) == [
        ipaddress.ip_address("10.0.0.5"), ipaddress.ip_address("::1")]
    assert certs.identity(cert_path.read_bytes()).sans == ("orchestrator.lab", "10.0.0.5", "::1")
    with pytest.raises(ValueError, match="bad host 'no spaces'"):
        certs.issue(ca_dir, "w", "worker", hosts=["no spaces"])
    assert not (ca_dir / "w.pem").exists()


def test_issue_refuses_to_overwrite_unless_forced(ca_dir: Path) -> None:
    cert_path, key_path = certs.issue(ca_dir, "w1", "worker")
    before = cert_path.read_bytes(), key_path.read_bytes()
    with pytest.raises(FileExistsError, match=r"w1\.pem exists: --force replaces it"):
        certs.issue(ca_dir, "w1", "worker")
    assert (cert_path.read_bytes(), key_path.read_bytes()) == before
    certs.issue(ca_dir, "w1", "learner", force=True)
    assert certs.identity(cert_path.read_bytes()).role == "learner"
    assert key_path.read_bytes() != before[1] and mode(key_path) == 0o600


@pytest.mark.parametrize("name", ["", "-w", ".w", "_w", "a/b", "../w", "a b", "w" * 65, "wörker", "ca", "CA",
                                  "w1-key"])
def test_bad_names_are_refused(ca_dir: Path, name: str) -> None:
    with pytest.raises(ValueError, match=r"^(bad name|name .* is reserved)"):
        certs.issue(ca_dir, name, "worker")
    assert sorted(p.name for p in ca_dir.iterdir()) == ["ca-key.pem", "ca.pem"]


def test_unknown_role_lists_the_roles(ca_dir: Path) -> None:
    with pytest.raises(ValueError) as e:
        certs.issue(ca_dir, "w1", "admin")
    assert str(e.value) == "unknown role 'admin': use one of orchestrator, router, worker, learner, user"
    assert not (ca_dir / "w1.pem").exists()


def test_issue_needs_the_ca_and_stays_within_its_life(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="run `gplab certs init"):
        certs.issue(tmp_path, "w1", "worker")
    certs.init_ca(tmp_path, days=10)
    with pytest.raises(ValueError, match="outlive the CA"):
        certs.issue(tmp_path, "w1", "worker")
    certs.issue(tmp_path, "w1", "worker", days=9)
    with pytest.raises(ValueError, match="bad validity 0 days"):
        certs.issue(tmp_path, "w2", "worker", days=0)


def test_owner_chowns_key_and_cert(ca_dir: Path) -> None:
    me = pwd.getpwuid(os.getuid()).pw_name
    group = grp.getgrgid(os.getgid()).gr_name
    cert_path, key_path = certs.issue(ca_dir, "w1", "worker", owner=me)
    for p in (cert_path, key_path):
        assert (p.stat().st_uid, p.stat().st_gid) == (os.getuid(), pwd.getpwnam(me).pw_gid)
    assert mode(key_path) == 0o600
    cert_path, key_path = certs.issue(ca_dir, "w2", "worker", owner=f"{me}:{group}")
    assert (key_path.stat().st_uid, key_path.stat().st_gid) == (os.getuid(), os.getgid())


def test_unknown_owner_is_refused_before_writing(ca_dir: Path) -> None:
    user = "gplab-no-such-user-7f3a"
    with pytest.raises(KeyError):
        pwd.getpwnam(user)
    with pytest.raises(ValueError, match=f"no such user '{user}'"):
        certs.issue(ca_dir, "w1", "worker", owner=user)
    me = pwd.getpwuid(os.getuid()).pw_name
    with pytest.raises(ValueError, match="no such group 'gplab-no-such-group-7f3a'"):
        certs.issue(ca_dir, "w1", "worker", owner=f"{me}:gplab-no-such-group-7f3a")
    assert sorted(p.name for p in ca_dir.iterdir()) == ["ca-key.pem", "ca.pem"]


# ---------------------------------------------------------------------------------------- verify


def test_verify_refuses_another_ca(tmp_path: Path, ca_dir: Path) -> None:
    cert_path, _ = certs.issue(ca_dir, "w1", "worker")
    same_name = certs.init_ca(tmp_path / "other")  # also "gplab default CA": only the signature tells them apart
    with pytest.raises(ValueError, match="signature does not verify against this CA"):
        certs.verify(cert_path.read_bytes(), same_name.read_bytes())
    other_lab = certs.init_ca(tmp_path / "lab2", lab="lab2")
    with pytest.raises(ValueError, match="not issued by this CA: issuer 'gplab default CA', CA 'gplab lab2 CA'"):
        certs.verify(cert_path.read_bytes(), other_lab.read_bytes())
    with pytest.raises(ValueError, match="names no gplab role"):  # the CA itself is no identity
        certs.verify((ca_dir / "ca.pem").read_bytes(), (ca_dir / "ca.pem").read_bytes())
    with pytest.raises(ValueError, match="not a PEM certificate"):
        certs.verify((ca_dir / "w1-key.pem").read_bytes(), (ca_dir / "ca.pem").read_bytes())


def test_verify_checks_the_dates(ca_dir: Path) -> None:
    now = dt.datetime.now(dt.UTC)
    ca_cert, ca_key = certs.build_ca(days=30, not_before=now - dt.timedelta(days=10))
    ca_pem = ca_cert.public_bytes(serialization.Encoding.PEM)
    old, _ = certs.build_leaf(ca_cert, ca_key, "w1", "worker", days=1, not_before=now - dt.timedelta(days=3))
    old_pem = old.public_bytes(serialization.Encoding.PEM)
    assert certs.identity(old_pem).name == "w1"  # readable, signed by the CA ...
    with pytest.raises(ValueError, match="the certificate expired on"):  # ... but no longer trusted
        certs.verify(old_pem, ca_pem)
    assert certs.verify(old_pem, ca_pem, now=now - dt.timedelta(days=2, hours=12)).name == "w1"
    early, _ = certs.build_leaf(ca_cert, ca_key, "w1", "worker", days=15, not_before=now - dt.timedelta(days=20))
    with pytest.raises(ValueError, match="the CA is not valid before"):  # the CA's dates count too
        certs.verify(early.public_bytes(serialization.Encoding.PEM), ca_pem, now=now - dt.timedelta(days=15))
    ca_pem = (ca_dir / "ca.pem").read_bytes()
    cert_path, _ = certs.issue(ca_dir, "w2", "worker")
    with pytest.raises(ValueError, match="the certificate is not valid before"):
        certs.verify(cert_path.read_bytes(), ca_pem, now=now - dt.timedelta(days=1))
    with pytest.raises(ValueError, match="the certificate expired on"):
        certs.verify(cert_path.read_bytes(), ca_pem, now=now + dt.timedelta(days=826))


def test_describe(ca_dir: Path) -> None:
    cert_path, _ = certs.issue(ca_dir, "orch", "orchestrator")
    lines = certs.describe(cert_path.read_bytes())
    assert lines[:5] == ["CN:        orch", "role (OU): orchestrator", "lab (O):   default",
                         "issuer:    gplab default CA", "SANs:      DNS:orch, DNS:localhost, IP:127.0.0.1"]
    assert lines[5].startswith("not after: ") and lines[5].endswith(" UTC")


# ---------------------------------------------------------------------------------------- the CLI


def gplab(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "orchestrator", "certs", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=30, env={**os.environ, **(env or {})})


def test_cli_init_issue_show(tmp_path: Path) -> None:
    d = tmp_path / "tls"
    r = gplab("init", "--lab", "lab7", env={"GPLAB_TLS_DIR": str(d)})  # the directory from the environment
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [f"wrote {d}/ca-key.pem (CA key, 0600: keep it offline once the lab's "
                                     "certificates are issued)",
                                     f"wrote {d}/ca.pem (CA certificate, 0644: copy it to every host of the lab)"]
    r = gplab("issue", "orch", "--role", "orchestrator", "--dir", str(d), "--host", "10.1.2.3", "orch.lab",
              "--host", "localhost", "--days", "30", "--owner", pwd.getpwuid(os.getuid()).pw_name)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [f"wrote {d}/orch-key.pem (private key, 0600)",
                                     f"wrote {d}/orch.pem (orchestrator certificate, 0644)"]
    ident = certs.verify((d / "orch.pem").read_bytes(), (d / "ca.pem").read_bytes())
    assert (ident.role, ident.lab, ident.sans) == ("orchestrator", "lab7", ("10.1.2.3", "orch.lab", "localhost"))
    r = gplab("show", str(d / "orch.pem"))
    assert r.returncode == 0, r.stderr
    assert "role (OU): orchestrator" in r.stdout and "SANs:      IP:10.1.2.3, DNS:orch.lab, DNS:localhost" in r.stdout


def test_cli_refusals_exit_2(ca_dir: Path) -> None:
    d = str(ca_dir)
    r = gplab("init", "--dir", d)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "already has a lab CA" in r.stderr, r.stderr
    r = gplab("issue", "w1", "--role", "admin", "--dir", d)
    assert r.returncode == 2 and "orchestrator, router, worker, learner, user" in r.stderr.replace("'", ""), r.stderr
    r = gplab("issue", "-bad/name", "--role", "worker", "--dir", d)  # argparse would take "-bad" for an option
    assert r.returncode == 2, r.stderr
    r = gplab("issue", "bad/name", "--role", "worker", "--dir", d, "--owner", "gplab-no-such-user-7f3a")
    assert r.returncode == 2 and r.stderr.startswith("gplab certs: bad name 'bad/name'"), r.stderr
    assert sorted(p.name for p in ca_dir.iterdir()) == ["ca-key.pem", "ca.pem"]


def test_cli_overwrite_owner_and_show_errors(ca_dir: Path) -> None:
    d = str(ca_dir)
    assert gplab("issue", "w1", "--role", "worker", "--dir", d).returncode == 0
    r = gplab("issue", "w1", "--role", "worker", "--dir", d)
    assert r.returncode == 2 and r.stderr == f"gplab certs: {d}/w1.pem exists: --force replaces it\n"
    assert gplab("issue", "w1", "--role", "worker", "--dir", d, "--force").returncode == 0
    r = gplab("issue", "w2", "--role", "worker", "--dir", d, "--owner", "gplab-no-such-user-7f3a")
    assert r.returncode == 2 and "no such user 'gplab-no-such-user-7f3a'" in r.stderr
    r = gplab("show", f"{d}/w1-key.pem")
    assert (r.returncode, r.stderr) == (2, "gplab certs: input is not a PEM certificate\n")


# ---------------------------------------------------------------------------------------- mutual TLS over Zenoh


def tls(d: Path, name: str, listen: bool, ca: Path | None = None) -> dict[str, object]:
    """transport/link/tls as in deploy/zenoh/*.json5: the certificate ``name`` of ``d`` for both directions."""
    conf: dict[str, object] = {"root_ca_certificate": str(ca or d / "ca.pem"), "enable_mtls": True,
                               "connect_private_key": str(d / f"{name}-key.pem"),
                               "connect_certificate": str(d / f"{name}.pem")}
    if listen:
        conf |= {"listen_private_key": str(d / f"{name}-key.pem"), "listen_certificate": str(d / f"{name}.pem")}
    return {"link": {"tls": conf}}


def router_config(d: Path, name: str, port: int) -> zenoh.Config:
    return zenoh.Config.from_json5(json.dumps({
        "mode": "router", "listen": {"endpoints": [f"tls/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": tls(d, name, listen=True)}))


def client_config(d: Path, name: str, endpoint: str, ca: Path | None = None) -> zenoh.Config:
    """A client that gives up after 1.5 s when the router does not accept it."""
    return zenoh.Config.from_json5(json.dumps({
        "mode": "client", "connect": {"endpoints": [endpoint], "timeout_ms": 1500, "exit_on_failure": True},
        "scouting": {"multicast": {"enabled": False}}, "transport": tls(d, name, listen=False, ca=ca)}))


def reply_echo(q: zenoh.Query) -> None:
    q.reply(q.key_expr, b"echo:" + (q.payload.to_bytes() if q.payload is not None else b""))


@pytest.fixture
def tls_router(ca_dir: Path) -> Iterator[tuple[Path, int]]:
    certs.issue(ca_dir, "orchestrator", "orchestrator")  # SAN orchestrator, localhost, 127.0.0.1
    port = free_port()
    router = zenoh.open(router_config(ca_dir, "orchestrator", port))
    queryable = router.declare_queryable("gplab/default/test/echo", reply_echo)
    try:
        yield ca_dir, port
    finally:
        queryable.undeclare()
        router.close()


def echo(s: zenoh.Session, payload: bytes) -> bytes | None:
    for _ in range(10):  # the client's interest in the router's queryable may lag the session's opening
        for reply in s.get("gplab/default/test/echo", payload=payload, timeout=1.0):
            if reply.ok is not None:
                return bytes(reply.ok.payload.to_bytes())
    return None


def published(d: Path, name: str, endpoint: str) -> list[bytes]:
    """What a subscriber receives of a second client's puts, both through the TLS router."""
    got: list[bytes] = []
    seen = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        got.append(bytes(sample.payload.to_bytes()))
        seen.set()

    listener = zenoh.open(client_config(d, name, endpoint))
    try:
        sub = listener.declare_subscriber("gplab/default/test/events", on_sample)
        publisher = zenoh.open(client_config(d, name, endpoint))
        try:
            for _ in range(25):  # until the router has the subscriber's declaration
                publisher.put("gplab/default/test/events", b"e1")
                if seen.wait(0.2):
                    break
        finally:
            publisher.close()
        sub.undeclare()
    finally:
        listener.close()
    return got


@pytest.mark.integration
@pytest.mark.timeout(30)
def test_mutual_tls_zenoh_round_trip(tls_router: tuple[Path, int]) -> None:
    d, port = tls_router
    certs.issue(d, "worker-1", "worker")
    for endpoint in (f"tls/localhost:{port}", f"tls/127.0.0.1:{port}"):  # the DNS and the IP subjectAltName
        s = zenoh.open(client_config(d, "worker-1", endpoint))
        try:
            assert echo(s, b"hi") == b"echo:hi"
        finally:
            s.close()
    assert published(d, "worker-1", f"tls/localhost:{port}")[:1] == [b"e1"]


@pytest.mark.integration
@pytest.mark.timeout(30)
def test_mutual_tls_refuses_a_certificate_of_another_ca(tls_router: tuple[Path, int], tmp_path: Path) -> None:
    d, port = tls_router
    other = tmp_path / "other"
    certs.init_ca(other)  # same CA name, different key
    certs.issue(other, "worker-1", "worker")
    # it trusts the lab CA (so it accepts the router) but presents a certificate the lab CA did not sign
    with pytest.raises(zenoh.ZError):
        s = zenoh.open(client_config(other, "worker-1", f"tls/localhost:{port}", ca=d / "ca.pem"))
        s.close()


def test_the_parser_does_not_load_cryptography() -> None:
    code = ("import sys; from orchestrator.cli import build_parser; build_parser().parse_args(['certs', 'show', 'x']); "
            "print('cryptography' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert r.stdout.strip() == "False", r.stderr
