"""``gplab certs``: the lab CA and one certificate per role and host, for Zenoh's mutual TLS.

Layout of a certificate directory (default ``$GPLAB_TLS_DIR``, else ``/etc/gplab/tls``)::

    ca.pem            the lab CA's certificate (0644): copy it to every host
    ca-key.pem        the CA's private key (0600): keep it offline once the lab's certificates exist
    NAME.pem          one identity (0644): subject CN = NAME, OU = its role, O = "gplab <lab>"
    NAME-key.pem      its private key (0600; ``owner`` hands it to the service's user)

Every key is ECDSA P-256 and every signature ECDSA with SHA-256. A leaf certificate carries both
serverAuth and clientAuth (in Zenoh every host both listens and connects) and the DNS names / IP
addresses that peers dial in its subjectAltName. Access rules key on :class:`Identity` (``name``,
``role``, ``lab``); :func:`verify` checks a certificate against the lab CA before it is trusted.

Files are written whole or not at all: each goes to a temporary file in the same directory, is
fsynced and given its mode (and owner) there, and only then renamed over its final name.

Errors are :class:`ValueError` (bad input, a certificate that does not verify) and
:class:`OSError` (:class:`FileExistsError` for a refusal to overwrite, :class:`FileNotFoundError`
for a missing CA), each with a one-line reason.
"""

from __future__ import annotations

import datetime as dt
import grp
import ipaddress
import os
import pwd
import re
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from orchestrator.security import ROLES
from orchestrator.security.identities import (
    Identity,
    _fmt_time,
    _lab_of,
    _load_cert,
    _now,
    check_name,
    check_role,
    describe,
    identity,
    verify,
)

__all__ = [
    "CA_CERT", "CA_DAYS", "CA_KEY", "CERT_MODE", "DEFAULT_DIR", "DEFAULT_LAB", "ENV_DIR", "KEY_MODE", "LEAF_DAYS",
    "ROLES", "Identity", "build_ca", "build_leaf", "check_name", "check_role", "default_dir", "default_hosts",
    "describe", "identity", "init_ca", "issue", "load_ca", "parse_host", "verify",
]

DEFAULT_DIR = Path("/etc/gplab/tls")
ENV_DIR = "GPLAB_TLS_DIR"
DEFAULT_LAB = "default"
CA_CERT = "ca.pem"
CA_KEY = "ca-key.pem"
CA_DAYS = 3650
LEAF_DAYS = 825
CERT_MODE = 0o644
KEY_MODE = 0o600
#: Roles whose default subjectAltName also names loopback (they listen for local tools).
LISTENING_ROLES = ("orchestrator", "router")
#: ``not_valid_before`` is set this far back so a host whose clock runs a little late accepts a new certificate.
CLOCK_SKEW = dt.timedelta(minutes=5)
MAX_DAYS = 100 * 366

_DNS_LABEL = re.compile(r"(?!-)[A-Za-z0-9_-]{1,63}(?<!-)")
_SIGNATURE_HASH = hashes.SHA256()

CertKey = ec.EllipticCurvePrivateKey | rsa.RSAPrivateKey


def default_dir() -> Path:
    """The certificate directory: ``$GPLAB_TLS_DIR``, else ``/etc/gplab/tls``."""
    return Path(os.environ.get(ENV_DIR) or DEFAULT_DIR)


def _check_leaf_name(name: str) -> str:
    check_name(name)
    low = name.lower()
    if low == "ca" or low.endswith("-key"):
        raise ValueError(f"name {name!r} is reserved: its files would clash with {CA_CERT} / {CA_KEY} or with "
                         "another identity's NAME-key.pem")
    return name


def _check_days(days: int) -> int:
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= MAX_DAYS:
        raise ValueError(f"bad validity {days!r} days: use a whole number from 1 to {MAX_DAYS}")
    return days


def _is_dns_name(value: str) -> bool:
    return 0 < len(value) <= 253 and all(_DNS_LABEL.fullmatch(label) for label in value.split("."))


def parse_host(value: str) -> x509.GeneralName:
    """A subjectAltName entry: an IP address (IPv4, IPv6, ``[v6]``) becomes ``IPAddress``, else ``DNSName``."""
    text = value.strip()
    try:
        return x509.IPAddress(ipaddress.ip_address(text[1:-1] if text.startswith("[") else text))
    except ValueError:
        pass
    if not _is_dns_name(text):
        raise ValueError(f"bad host {value!r}: not an IP address or a DNS name (letters, digits, '-', '_' in "
                         "dot-separated labels)")
    return x509.DNSName(text.lower())


def default_hosts(name: str, role: str) -> list[str]:
    """The subjectAltName when no host is given: ``name`` (when it is a DNS name), plus ``localhost`` and
    ``127.0.0.1`` for the roles that listen (orchestrator, router)."""
    hosts = [name] if _is_dns_name(name) else []
    if role in LISTENING_ROLES:
        hosts += ["localhost", "127.0.0.1"]
    return hosts


def _sans(hosts: Iterable[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for h in hosts:
        entry = parse_host(h)
        if entry not in out:
            out.append(entry)
    return out


def _resolve_owner(owner: str | None) -> tuple[int, int] | None:
    """``USER[:GROUP]`` as ``(uid, gid)``; the group defaults to the user's primary group."""
    if owner is None:
        return None
    user, _, group = owner.partition(":")
    if not user:
        raise ValueError(f"bad owner {owner!r}: use USER or USER:GROUP")
    try:
        pw = pwd.getpwnam(user)
    except KeyError:
        raise ValueError(f"owner: no such user {user!r} on this host (create it first, e.g. "
                         f"`useradd --system {user}`)") from None
    gid = pw.pw_gid
    if group:
        try:
            gid = grp.getgrnam(group).gr_gid
        except KeyError:
            raise ValueError(f"owner: no such group {group!r} on this host") from None
    return pw.pw_uid, gid


# ---------------------------------------------------------------------------------------- building


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _lab_org(lab: str) -> str:
    return f"gplab {lab}"


def build_ca(lab: str = DEFAULT_LAB, days: int = CA_DAYS, not_before: dt.datetime | None = None,
             ) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A new self-signed lab CA (in memory): ECDSA P-256, CA with path length 0, certificate and CRL signing."""
    check_name(lab, "lab")
    _check_days(days)
    start = not_before or _now()
    key = _new_key()
    subject = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, _lab_org(lab)),
                         x509.NameAttribute(NameOID.COMMON_NAME, f"gplab {lab} CA")])
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start - CLOCK_SKEW)
        .not_valid_after(start + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(ski, critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False)
        .sign(key, _SIGNATURE_HASH)
    )
    return cert, key


def build_leaf(ca_cert: x509.Certificate, ca_key: CertKey, name: str, role: str, hosts: Sequence[str] = (),
               days: int = LEAF_DAYS, not_before: dt.datetime | None = None,
               ) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A new identity signed by the CA (in memory). Valid from ``not_before`` (default now, less
    :data:`CLOCK_SKEW`) for ``days``; it may not outlive the CA. ``hosts`` defaults to :func:`default_hosts`."""
    _check_leaf_name(name)
    check_role(role)
    _check_days(days)
    sans = _sans(hosts or default_hosts(name, role))
    if not sans:
        raise ValueError(f"name {name!r} is not a DNS name: give the host names or addresses peers dial (--host)")
    start = not_before or _now()
    not_after = start + dt.timedelta(days=days)
    if not_after > ca_cert.not_valid_after_utc:
        raise ValueError(f"{days} days would outlive the CA, which expires {_fmt_time(ca_cert.not_valid_after_utc)}: "
                         "issue for fewer days or renew the CA")
    key = _new_key()
    subject = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, _lab_org(_lab_of(ca_cert.subject) or
                                                                                 DEFAULT_LAB)),
                         x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role),
                         x509.NameAttribute(NameOID.COMMON_NAME, name)])
    try:
        ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
        aki = x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski)
    except x509.ExtensionNotFound:
        aki = x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start - CLOCK_SKEW)
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        # TLS 1.3 (and 1.2 ECDHE_ECDSA) signs the handshake with this key; the key exchange is ephemeral,
        # so digitalSignature is the only usage it needs
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                     crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                       critical=False)
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(aki, critical=False)
        .sign(ca_key, _SIGNATURE_HASH)
    )
    return cert, key


def _key_pem(key: CertKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


# ---------------------------------------------------------------------------------------- files


def _stage(d: Path, final: str, data: bytes, mode: int, owner: tuple[int, int] | None) -> Path:
    """Write ``data`` to a temporary file in ``d`` with its final mode and owner, fsynced."""
    fd, tmp = tempfile.mkstemp(dir=d, prefix=f".{final}.", suffix=".tmp")  # created 0600
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            if owner is not None:
                os.fchown(f.fileno(), *owner)
            os.fchmod(f.fileno(), mode)
            os.fsync(f.fileno())
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return Path(tmp)


def _write_all(d: Path, files: Sequence[tuple[str, bytes, int]], owner: tuple[int, int] | None = None) -> list[Path]:
    """Stage every file, then rename them into place (keys first) and fsync the directory."""
    staged: list[tuple[Path, Path]] = []
    try:
        for final, data, mode in files:
            staged.append((_stage(d, final, data, mode, owner), d / final))
        for tmp, dst in staged:
            os.replace(tmp, dst)
    finally:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
    dfd = os.open(d, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)
    return [dst for _, dst in staged]


def init_ca(dir: str | os.PathLike[str], lab: str = DEFAULT_LAB, days: int = CA_DAYS, force: bool = False) -> Path:
    """Create ``dir`` (if needed) with a new lab CA: ``ca-key.pem`` (0600) and ``ca.pem`` (0644).

    Returns the path of ``ca.pem``.

    Raises:
        FileExistsError: a CA is already there (``force`` replaces it, and with it the trust of every
            certificate it signed).
    """
    d = Path(dir)
    check_name(lab, "lab")
    _check_days(days)
    if not force:
        for f in (CA_KEY, CA_CERT):
            if (d / f).exists():
                raise FileExistsError(f"{d / f} exists: this directory already has a lab CA (--force replaces it; "
                                      "every certificate it signed stops being trusted)")
    d.mkdir(mode=0o755, parents=True, exist_ok=True)
    cert, key = build_ca(lab, days)
    _write_all(d, [(CA_KEY, _key_pem(key), KEY_MODE), (CA_CERT, _cert_pem(cert), CERT_MODE)])
    return d / CA_CERT


def load_ca(dir: str | os.PathLike[str]) -> tuple[x509.Certificate, CertKey]:
    """The CA certificate and key of ``dir``, checked to belong together."""
    d = Path(dir)
    cert_path, key_path = d / CA_CERT, d / CA_KEY
    if not key_path.exists():
        raise FileNotFoundError(f"no CA key {key_path}: run `gplab certs init --dir {d}` first, or issue on the host "
                                "that keeps the lab's CA key")
    if not cert_path.exists():
        raise FileNotFoundError(f"no CA certificate {cert_path} next to {key_path}")
    cert = _load_cert(cert_path.read_bytes(), str(cert_path))
    try:
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{key_path} is not an unencrypted PEM private key ({e})") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey | rsa.RSAPrivateKey):
        raise ValueError(f"{key_path}: unsupported CA key type {type(key).__name__} (use ECDSA or RSA)")
    spki = serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    if key.public_key().public_bytes(*spki) != cert.public_key().public_bytes(*spki):
        raise ValueError(f"{key_path} is not the key of {cert_path}")
    return cert, key


def issue(dir: str | os.PathLike[str], name: str, role: str, hosts: Sequence[str] = (), days: int = LEAF_DAYS,
          owner: str | None = None, force: bool = False) -> tuple[Path, Path]:
    """Issue the identity ``name`` with ``role``, signed by the CA in ``dir``.

    Writes ``NAME.pem`` (0644) and ``NAME-key.pem`` (0600) into ``dir``, both owned by ``owner``
    (``USER[:GROUP]``) when given, and returns ``(cert_path, key_path)``. ``hosts`` (DNS names or IP
    addresses) make the subjectAltName; empty, it is :func:`default_hosts`.

    Raises:
        ValueError: a bad name, role, host, validity or owner (nothing is written).
        FileExistsError: ``NAME.pem`` (or its key) exists and ``force`` is not set.
        FileNotFoundError: ``dir`` has no CA.
    """
    d = Path(dir)
    _check_leaf_name(name)
    check_role(role)
    _check_days(days)
    uid_gid = _resolve_owner(owner)
    cert_path, key_path = d / f"{name}.pem", d / f"{name}-key.pem"
    if not force:
        for p in (cert_path, key_path):
            if p.exists():
                raise FileExistsError(f"{p} exists: --force replaces it")
    ca_cert, ca_key = load_ca(d)
    cert, key = build_leaf(ca_cert, ca_key, name, role, hosts, days)
    _write_all(d, [(key_path.name, _key_pem(key), KEY_MODE), (cert_path.name, _cert_pem(cert), CERT_MODE)], uid_gid)
    return cert_path, key_path


# ---------------------------------------------------------------------------------------- reading
