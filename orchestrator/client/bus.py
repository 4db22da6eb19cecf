"""Zenoh session set-up and typed calls of the orchestrator's endpoints (the daemon, SDK, CLI, workers).

The orchestrator opens a **router**; everything else is a **client** of it. Multicast scouting is
always off (the lab's topology is explicit). :func:`call` sends a typed request to one endpoint of
the table in :mod:`schemas.endpoints` and returns its typed reply; a refusal comes back as a Zenoh
error reply holding an :class:`~schemas.messages.ErrorReply`, which :func:`query` turns back into the
matching :class:`~schemas.errors.GplabError`. :class:`Client` binds a session to one lab (what the
SDK, the lease loop and the learner's trial fetcher hold) and to this process's bus identity
(:func:`config_identity`), which ends the keys of a lease's endpoints (:func:`schemas.keys.orch_as`).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import os
import time
from typing import Any, TypeVar

import zenoh
from pydantic import BaseModel, ValidationError

from schemas import keys
from schemas.endpoints import STATUS, Endpoint, encode
from schemas.errors import GplabError, UnavailableError, error_from_code
from schemas.keys import DEFAULT_ENDPOINT
from schemas.messages import ErrorReply, StatusRequest

#: How often a waiting client tries the router again (Zenoh's ``connect/retry``): from 0.25 s, doubling up to 1 s.
#: Zenoh's default (1 s doubling up to 4 s) let a worker come back up to 4 s after a restarted orchestrator
#: was up again, close to the 5 s restart grace its leases get.
RECONNECT = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2.0}
#: The error payload Zenoh itself answers a query with when its timeout passes without a final reply.
ZENOH_TIMEOUT = b"Timeout"

Req = TypeVar("Req", bound=BaseModel)
Rep = TypeVar("Rep", bound=BaseModel | bytes)


def default_endpoint() -> str:
    return os.environ.get("GPLAB_CONNECT", DEFAULT_ENDPOINT)


def base_config(config_file: str | None) -> zenoh.Config:
    path = config_file or os.environ.get("GPLAB_ZENOH_CONFIG")
    return zenoh.Config.from_file(path) if path else zenoh.Config()


class OpenBindError(ValueError):
    """A router would listen beyond this host without authenticating who connects (``--insecure`` allows it)."""


#: Link protocols that encrypt (TLS underneath); they authenticate clients only with mutual TLS.
SECURE_PROTOCOLS = ("tls", "quic")
#: Link protocols that never leave the host.
LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock")
#: Where a root CA may be named: the config's ``transport/link/tls``, and an endpoint's own ``#`` settings.
_CONFIG_CA = ("root_ca_certificate", "root_ca_certificate_base64")
_ENDPOINT_CA = ("root_ca_certificate_file", "root_ca_certificate_raw", "root_ca_certificate_base64")


def _configured_listen(conf: zenoh.Config) -> list[str]:
    """The listen endpoints a config file names (none when it keeps Zenoh's default, which binds every address)."""
    value = json.loads(conf.get_json("listen/endpoints"))
    if value == json.loads(zenoh.Config().get_json("listen/endpoints")):
        return []
    if isinstance(value, dict):  # per-mode endpoints: this process is a router
        value = value.get("router", [])
    return [str(v) for v in value or []]


def listen_endpoints(listen: list[str] | None, config_file: str | None = None) -> list[str]:
    """What a router listens on: the config file's ``listen/endpoints`` plus every ``listen`` one (``--listen``
    adds, it never replaces), or the loopback default when both are empty."""
    out = _configured_listen(base_config(config_file))
    out += [e for e in listen or [] if e not in out]
    return out or [DEFAULT_ENDPOINT]


def _host_of(endpoint: str) -> tuple[str, str]:
    """``(protocol, host)`` of a Zenoh endpoint ``proto/host:port[?meta][#conf]``."""
    proto, _, rest = endpoint.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if address.startswith("["):
        host = address[1:].split("]", 1)[0]
    else:
        host = address.rsplit(":", 1)[0] if ":" in address else address
    return proto.lower(), host.lower()


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # any other name may resolve to an address others reach


def has_password(conf: zenoh.Config) -> bool:
    """Whether the config authenticates links with ``transport/auth/usrpwd`` (a user and password, or a dictionary)."""
    auth = json.loads(conf.get_json("transport/auth/usrpwd"))
    return bool(auth and (auth.get("dictionary_file") or (auth.get("user") and auth.get("password"))))


def _endpoint_settings(endpoint: str) -> dict[str, str]:
    """The ``key=value;...`` settings after an endpoint's ``#`` (Zenoh's per-endpoint link config)."""
    _, _, tail = endpoint.partition("#")
    pairs = (item.partition("=") for item in tail.split(";") if item)
    return {k.strip().lower(): v.strip() for k, _, v in pairs}


def requires_client_certificates(conf: zenoh.Config, endpoint: str) -> bool:
    """Whether a ``tls/`` or ``quic/`` listen endpoint admits only clients holding a certificate of a CA it names.

    That is mutual TLS: ``enable_mtls`` true and a root CA to check client certificates against (without one,
    Zenoh would fall back to the public web roots), each from the config's ``transport/link/tls`` (what
    ``deploy/zenoh/*.json5`` write) or from the endpoint's own ``#`` settings, which win.
    """
    tls = json.loads(conf.get_json("transport/link/tls")) or {}
    own = _endpoint_settings(endpoint)
    mtls = own.get("enable_mtls", str(tls.get("enable_mtls") or False)).lower() == "true"
    return mtls and (any(tls.get(k) for k in _CONFIG_CA) or any(own.get(k) for k in _ENDPOINT_CA))


def open_binds(endpoints: list[str], config_file: str | None = None) -> list[str]:
    """The endpoints others could reach without being authenticated: beyond loopback, with no password, a plain
    link or a ``tls/`` / ``quic/`` one without client certificates (:func:`requires_client_certificates`)."""
    conf = base_config(config_file)
    if has_password(conf):
        return []
    out = []
    for ep in endpoints:
        proto, host = _host_of(ep)
        if proto in LOCAL_PROTOCOLS or is_loopback(host):
            continue
        if proto in SECURE_PROTOCOLS and requires_client_certificates(conf, ep):
            continue
        out.append(ep)
    return out


def check_listen(endpoints: list[str], config_file: str | None = None, insecure: bool = False) -> None:
    """Refuse (:class:`OpenBindError`, saying what to add) a bind beyond loopback that authenticates nobody
    (:func:`open_binds`) unless ``insecure`` (then log a warning)."""
    bad = open_binds(endpoints, config_file)
    if not bad:
        return
    if not insecure:
        plain = [e for e in bad if _host_of(e)[0] not in SECURE_PROTOCOLS]
        weak = [e for e in bad if e not in plain]
        what, fix = [], []
        if plain:
            what.append(f"{', '.join(plain)} without TLS or a password")
            fix.append("use a tls/ endpoint with client certificates in --zenoh-config (see deploy/README.md)")
        if weak:
            what.append(f"{', '.join(weak)} without client certificates or a password: TLS alone encrypts, it lets "
                        "anyone in")
            fix.append("add enable_mtls: true and root_ca_certificate (the lab CA) under transport/link/tls of "
                       "--zenoh-config (as deploy/zenoh/orchestrator-tls.json5 does), or a transport/auth/usrpwd "
                       "password")
        raise OpenBindError(
            f"refusing to listen on {'; and on '.join(what)}. Anyone who reaches it could submit, cancel, read every "
            f"trial and forge results. {'; '.join(fix).capitalize()[:1]}{'; '.join(fix)[1:]}, or --insecure on a "
            "network you trust")
    logging.getLogger("gplab.bus").warning(
        "--insecure: listening on %s with no client authentication (neither client certificates nor a password); "
        "anyone who reaches it has the whole lab", ", ".join(bad))


def config_identity(conf: zenoh.Config) -> str:
    """This process's bus identity, the name the lab's access rules (``gplab acl``) know it by.

    Its client certificate's CN when the config does mutual TLS, else its ``usrpwd`` user, else
    :data:`~schemas.keys.ANONYMOUS` (loopback, ``--insecure``). A process with both a certificate and a
    user is known by the certificate's name here; give it one credential (or the same name in both).
    A user name outside the name rules is returned as it is: the lease keys it would end refuse it
    (:func:`schemas.keys.orch_as`), the other calls do not need it.

    Raises:
        ValueError: the certificate cannot be read, or its CN is outside the name rules.
    """
    tls = json.loads(conf.get_json("transport/link/tls")) or {}
    path = tls.get("connect_certificate")
    if tls.get("enable_mtls") and path:
        from orchestrator.security.identities import bus_name  # cryptography only when a certificate is named

        try:
            with open(path, "rb") as f:
                return bus_name(f.read(), f"certificate {path}")
        except OSError as e:
            raise ValueError(f"cannot read this process's certificate {path}: {e}") from None
    user = (json.loads(conf.get_json("transport/auth/usrpwd")) or {}).get("user")
    return str(user) if user else keys.ANONYMOUS


def insert_acl(conf: zenoh.Config, acl_file: str | None) -> None:
    """Put the ``access_control`` section of ``acl_file`` (JSON, as ``gplab acl`` writes it) into ``conf``."""
    if acl_file is None:
        return
    try:
        with open(acl_file, encoding="utf-8") as f:
            section = json.loads(f.read())
    except (OSError, ValueError) as e:
        raise ValueError(f"--acl {acl_file}: {e}") from None
    if not isinstance(section, dict) or "rules" not in section:
        raise ValueError(f"--acl {acl_file}: expected an access_control section (write it with `gplab acl`)")
    conf.insert_json5("access_control", json.dumps(section))


def router_config(listen: list[str], config_file: str | None = None, acl_file: str | None = None) -> zenoh.Config:
    """A router listening on exactly ``listen`` (see :func:`listen_endpoints` for the config file's own).

    ``config_file`` (or ``GPLAB_ZENOH_CONFIG``) is a Zenoh JSON5 file to start from, for TLS and
    authentication (see ``deploy/``); the mode, ``listen`` endpoints and scouting are set on top.
    """
    conf = base_config(config_file)
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", "false")
    insert_acl(conf, acl_file)
    return conf


def client_config(connect: list[str], wait_forever: bool = False, config_file: str | None = None) -> zenoh.Config:
    """A client of the orchestrator's router.

    With ``wait_forever`` (workers, learners) the session waits for the router and reconnects after
    it restarts, trying every :data:`RECONNECT` period; without it (SDK, CLI) opening fails at once when
    no router answers.
    ``config_file`` (or ``GPLAB_ZENOH_CONFIG``) is a Zenoh JSON5 file to start from (TLS, auth).
    """
    conf = base_config(config_file)
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if wait_forever:
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
        if json.loads(conf.get_json("connect/retry")) is None:  # a config file's own retry settings win
            conf.insert_json5("connect/retry", json.dumps(RECONNECT))
    return conf


def open_client(connect: str | list[str] | None = None, wait_forever: bool = False) -> zenoh.Session:
    endpoints = [connect] if isinstance(connect, str) else (connect or [default_endpoint()])
    try:
        return zenoh.open(client_config(endpoints, wait_forever))
    except zenoh.ZError as e:
        raise UnavailableError(
            f"cannot reach the orchestrator at {', '.join(endpoints)}: {e}. Is `gplab orchestrator` or "
            "`gplab up` running? (set --connect or GPLAB_CONNECT)") from None


def query(session: zenoh.Session, key: str, payload: bytes, timeout: float = 10.0) -> bytes:
    """Send raw bytes to one queryable and return the raw reply (tests and tools; see :func:`call`).

    Raises:
        UnavailableError: nobody answered within ``timeout``.
        GplabError: the orchestrator refused the request (the subclass matches its error code).
    """
    t0 = time.monotonic()
    replies = session.get(key, payload=payload, timeout=timeout)
    for reply in replies:
        if reply.ok is not None:
            return bytes(reply.ok.payload.to_bytes())
        err = reply.err
        if err is None:  # neither ok nor err: not a reply gplab sends
            continue
        raw = err.payload.to_bytes()
        if raw.strip() == ZENOH_TIMEOUT:  # Zenoh's own reply when the query's time ran out
            raise UnavailableError(f"no answer on {key} within {timeout:g} s (timed out): is the orchestrator "
                                   "running, or busy?")
        try:
            e = ErrorReply.model_validate_json(raw)
        except ValidationError:
            raise GplabError(raw.decode(errors="replace")) from None
        raise error_from_code(e.code, e.message)
    if time.monotonic() - t0 < timeout / 2:  # ended at once: nothing serves this key for this caller
        raise UnavailableError(f"no answer on {key}: nothing serves it for this caller. Is the orchestrator running "
                               "on this lab, and do the lab's access rules (gplab acl) let this identity query it?")
    raise UnavailableError(f"no answer on {key} within {timeout:g} s: is the orchestrator running on this lab?")


def call(session: zenoh.Session, lab: str, endpoint: Endpoint[Req, Rep], body: Req, timeout: float = 10.0,
         identity: str = keys.ANONYMOUS) -> Rep:
    """Send a typed request to one orchestrator endpoint and return its typed reply.

    ``identity`` (this process's bus identity, :func:`config_identity`) ends the key of a lease's
    endpoints (``lease``, ``renew``, ``complete``): the orchestrator binds a lease to the identity
    that took it.

    Raises:
        UnavailableError: nobody answered within ``timeout``.
        GplabError: the orchestrator refused the request (the subclass matches its error code).
        SpecError: the reply does not validate (a peer speaking another version).
    """
    return endpoint.decode_reply(query(session, keys.orch_as(lab, endpoint.name, identity), encode(body), timeout))


class Client:
    """A Zenoh session bound to one lab's orchestrator.

    Args:
        session: An open client session (see :func:`open_client`).
        lab: The lab name (key prefix).
        timeout: Default seconds a call waits for its answer.
        identity: The session's bus identity (:func:`config_identity`), which ends its lease keys.
    """

    def __init__(self, session: zenoh.Session, lab: str = keys.DEFAULT_LAB, timeout: float = 10.0,
                 identity: str = keys.ANONYMOUS) -> None:
        self.session = session
        self.lab = lab
        self.timeout = timeout
        self.identity = identity

    @classmethod
    def connect(cls, endpoint: str | list[str] | None = None, lab: str = keys.DEFAULT_LAB, timeout: float = 10.0,
                wait_forever: bool = False) -> Client:
        """Open a client session to the orchestrator (see :func:`open_client`) bound to ``lab``, with the bus
        identity of ``GPLAB_ZENOH_CONFIG``'s credentials (:func:`config_identity`)."""
        identity = config_identity(base_config(None))  # before anything is opened: a bad certificate says so
        return cls(open_client(endpoint, wait_forever), lab, timeout, identity)

    def call(self, endpoint: Endpoint[Req, Rep], body: Req, timeout: float | None = None) -> Rep:
        """:func:`call` on this session, lab and identity (``timeout`` defaults to the client's)."""
        return call(self.session, self.lab, endpoint, body, self.timeout if timeout is None else timeout,
                    self.identity)

    def declare_presence(self, worker_id: str) -> Any:
        """Declare this process's liveliness token ``gplab/<lab>/alive/<identity>/<worker_id>``; ``undeclare()`` it."""
        return self.session.liveliness().declare_token(keys.alive(self.lab, worker_id, self.identity))

    def close(self) -> None:
        """Close the session; a close that times out (the link is gone) is logged, not raised."""
        try:
            self.session.close()
        except zenoh.ZError as e:
            logging.getLogger("gplab.bus").warning("closing the bus session: %s (is the link down?)", e)


def wait_ready(session: zenoh.Session, lab: str, timeout: float = 30.0) -> None:
    """Block until the orchestrator's queryables answer (they appear just after its router opens).

    Raises:
        UnavailableError: still no answer after ``timeout`` seconds.
    """
    deadline = time.monotonic() + timeout
    while True:
        try:
            call(session, lab, STATUS, StatusRequest(), timeout=2.0)
            return
        except UnavailableError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
