"""What a certificate says and whether to trust it: :class:`Identity`, :func:`identity`, :func:`verify`.

The reading side of ``gplab certs`` (:mod:`orchestrator.security.certs` makes and writes them, and
re-exports these). An identity is the subject's CN (``name``), OU (``role``) and O minus ``"gplab "``
(``lab``); :func:`verify` checks the signature against the lab CA and the validity dates first.
:func:`bus_name` is the name a process holding a certificate has on the bus: the identity that the
lab's access rules key on and that ends its lease keys (``orch/lease/<identity>``).
"""

from __future__ import annotations

import datetime as dt
import re
from dataclasses import dataclass

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric import ec, padding, rsa
from cryptography.x509.oid import NameOID

from orchestrator.security import ROLES

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


@dataclass(frozen=True)
class Identity:
    """Who a certificate names: subject CN (``name``), OU (``role``), O minus ``"gplab "`` (``lab``).

    ``issuer`` is the issuer's CN; ``sans`` the DNS names and IP addresses (as text) of its
    subjectAltName; ``not_after`` its expiry (UTC). A field the certificate lacks is ``""``.
    """

    name: str
    role: str
    lab: str
    issuer: str
    sans: tuple[str, ...]
    not_after: dt.datetime


# ---------------------------------------------------------------------------------------- checks


def check_name(value: str, what: str = "name") -> str:
    """Return ``value`` if it is 1-64 characters of ``[A-Za-z0-9._-]`` starting with a letter or digit."""
    if not isinstance(value, str) or not _NAME.fullmatch(value):
        raise ValueError(f"bad {what} {value!r}: use 1-64 letters, digits, '.', '_' or '-', starting with a letter "
                         "or digit")
    return value


def check_role(role: str) -> str:
    """Return ``role`` if it is one of :data:`ROLES`."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}: use one of {', '.join(ROLES)}")
    return role


def _attr(name: x509.Name, oid: x509.ObjectIdentifier) -> str:
    attrs = name.get_attributes_for_oid(oid)
    if not attrs:
        return ""
    v = attrs[0].value
    return v if isinstance(v, str) else v.decode("utf-8", "replace")


def _lab_of(name: x509.Name) -> str:
    org = _attr(name, NameOID.ORGANIZATION_NAME)
    return org[len("gplab "):] if org.startswith("gplab ") else ""


def _load_cert(pem: bytes, what: str = "input") -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(pem)
    except ValueError:
        raise ValueError(f"{what} is not a PEM certificate") from None


def _identity(cert: x509.Certificate) -> Identity:
    sans: list[str] = []
    try:
        ext = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        pass
    else:
        for entry in ext:
            if isinstance(entry, x509.DNSName):
                sans.append(entry.value)
            elif isinstance(entry, x509.IPAddress):
                sans.append(str(entry.value))
    return Identity(name=_attr(cert.subject, NameOID.COMMON_NAME),
                    role=_attr(cert.subject, NameOID.ORGANIZATIONAL_UNIT_NAME),
                    lab=_lab_of(cert.subject), issuer=_attr(cert.issuer, NameOID.COMMON_NAME), sans=tuple(sans),
                    not_after=cert.not_valid_after_utc)


def identity(cert_pem: bytes) -> Identity:
    """What a PEM certificate says about its subject. Nothing is verified: see :func:`verify`."""
    return _identity(_load_cert(cert_pem))


def bus_name(cert_pem: bytes, what: str = "the certificate") -> str:
    """The bus identity of whoever holds this certificate: its subject's CN, within the name rules.

    Raises:
        ValueError: not a PEM certificate, or a CN that is empty or outside the name rules.
    """
    name = _identity(_load_cert(cert_pem, what)).name
    return check_name(name, f"bus identity (CN) of {what}")


def _check_signature(cert: x509.Certificate, ca: x509.Certificate) -> None:
    alg = cert.signature_hash_algorithm
    if alg is None:
        raise ValueError(f"unsupported signature algorithm {cert.signature_algorithm_oid.dotted_string}")
    pub = ca.public_key()
    try:
        if isinstance(pub, ec.EllipticCurvePublicKey):
            pub.verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(alg))
        elif isinstance(pub, rsa.RSAPublicKey):
            pub.verify(cert.signature, cert.tbs_certificate_bytes, padding.PKCS1v15(), alg)
        else:
            raise ValueError(f"unsupported CA key type {type(pub).__name__}")
    except InvalidSignature:
        raise ValueError("the signature does not verify against this CA (signed by another CA with the same "
                         "name?)") from None


def _check_dates(cert: x509.Certificate, what: str, now: dt.datetime) -> None:
    if now < cert.not_valid_before_utc:
        raise ValueError(f"{what} is not valid before {_fmt_time(cert.not_valid_before_utc)}")
    if now > cert.not_valid_after_utc:
        raise ValueError(f"{what} expired on {_fmt_time(cert.not_valid_after_utc)}")


def verify(cert_pem: bytes, ca_pem: bytes, now: dt.datetime | None = None) -> Identity:
    """The identity of a certificate signed by the CA and valid at ``now`` (default: the current time).

    Checks that the issuer is the CA's subject, that the CA is a CA, the signature (ECDSA, or RSA for
    an older CA, over the to-be-signed bytes with the certificate's hash), both validity periods,
    and that the subject has a valid name and one of :data:`ROLES`.

    Raises:
        ValueError: with the reason it is not trusted.
    """
    cert, ca = _load_cert(cert_pem, "certificate"), _load_cert(ca_pem, "CA")
    issuer, ca_name = _attr(cert.issuer, NameOID.COMMON_NAME), _attr(ca.subject, NameOID.COMMON_NAME)
    if cert.issuer != ca.subject:
        raise ValueError(f"not issued by this CA: issuer {issuer!r}, CA {ca_name!r}")
    try:
        bc = ca.extensions.get_extension_for_class(x509.BasicConstraints).value
    except x509.ExtensionNotFound:
        bc = None
    if bc is None or not bc.ca:
        raise ValueError(f"{ca_name!r} is not a CA certificate (no basicConstraints CA:TRUE)")
    _check_signature(cert, ca)
    at = now or _now()
    _check_dates(cert, "the certificate", at)
    _check_dates(ca, "the CA", at)
    ident = _identity(cert)
    if not ident.role:
        raise ValueError(f"certificate {ident.name!r} names no gplab role (subject OU): use one of {', '.join(ROLES)}")
    check_role(ident.role)
    check_name(ident.name, "certificate name (CN)")
    return ident


def _fmt_time(t: dt.datetime) -> str:
    return t.astimezone(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def describe(cert_pem: bytes, now: dt.datetime | None = None) -> list[str]:
    """``gplab certs show``: CN, role (OU), lab, issuer CN, SANs and expiry, one line each."""
    cert = _load_cert(cert_pem)
    ident = _identity(cert)
    sans: list[str] = []
    try:
        ext = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        sans = [f"DNS:{e.value}" if isinstance(e, x509.DNSName) else f"IP:{e.value}" for e in ext
                if isinstance(e, x509.DNSName | x509.IPAddress)]
    except x509.ExtensionNotFound:
        pass
    try:
        is_ca = cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    except x509.ExtensionNotFound:
        is_ca = False
    at = now or _now()
    state = " (expired)" if at > ident.not_after else " (not yet valid)" if at < cert.not_valid_before_utc else ""
    return [
        f"CN:        {ident.name or '-'}",
        f"role (OU): {ident.role or ('- (a CA)' if is_ca else '-')}",
        f"lab (O):   {ident.lab or '-'}",
        f"issuer:    {ident.issuer or '-'}",
        f"SANs:      {', '.join(sans) or '-'}",
        f"not after: {_fmt_time(ident.not_after)}{state}",
    ]
