"""``gplab router``: a plain Zenoh router between a room of workers and the orchestrator.

zenohd's role (zenohd is packaged neither for pip nor for apt): it routes, it holds no state, it
serves no ``orch/*`` endpoint. Workers of a room connect to it; it connects to the orchestrator's
endpoint, so the room shares one link to the lab server. Its config is a Zenoh JSON5 file like the
orchestrator's (``deploy/zenoh/lab-router.json5``: mutual TLS with the router's own certificate); the
same rule holds for what it listens on: the file's endpoints plus ``--listen``, and an endpoint
beyond loopback that authenticates nobody (plain, or TLS without client certificates) is refused
unless a password or ``--insecure``. Workers reconnect by themselves when it restarts, and it
reconnects to the orchestrator by itself (``connect/timeout_ms`` -1).
"""

from __future__ import annotations

import json
import logging
from typing import Any

import zenoh

from orchestrator.client.bus import base_config, check_listen, insert_acl, listen_endpoints

log = logging.getLogger("gplab.router")


def _configured_connect(conf: zenoh.Config) -> list[str]:
    value = json.loads(conf.get_json("connect/endpoints"))
    if isinstance(value, dict):
        value = value.get("router", [])
    return [str(v) for v in value or []]


def router_session_config(listen: list[str] | None, connect: list[str] | None, config_file: str | None,
                          insecure: bool = False,
                          acl_file: str | None = None) -> tuple[zenoh.Config, list[str], list[str]]:
    """The router's Zenoh config, what it listens on and what it connects to.

    Raises:
        OpenBindError: an endpoint beyond loopback that authenticates nobody, without ``insecure``.
        ValueError: nothing to connect to (a router that reaches no orchestrator routes nothing).
    """
    endpoints = listen_endpoints(listen, config_file)
    check_listen(endpoints, config_file, insecure)
    conf = base_config(config_file)
    upstream = _configured_connect(conf)
    upstream += [e for e in connect or [] if e not in upstream]
    if not upstream:
        raise ValueError("the router connects to nothing: give --connect (the orchestrator's endpoint) or "
                         "connect/endpoints in its config")
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps(endpoints))
    conf.insert_json5("connect/endpoints", json.dumps(upstream))
    conf.insert_json5("connect/timeout_ms", "-1")  # wait for the orchestrator, and reconnect after it restarts
    conf.insert_json5("connect/exit_on_failure", "false")
    conf.insert_json5("scouting/multicast/enabled", "false")
    insert_acl(conf, acl_file)
    return conf, endpoints, upstream


class Router:
    """A running router: open it, watch it, close it."""

    def __init__(self, listen: list[str] | None = None, connect: list[str] | None = None,
                 config_file: str | None = None, insecure: bool = False, acl_file: str | None = None) -> None:
        conf, self.listen, self.upstream = router_session_config(listen, connect, config_file, insecure, acl_file)
        self.session: Any = zenoh.open(conf)
        log.info("router listening on %s, connected to %s", ", ".join(self.listen), ", ".join(self.upstream))

    crashed: BaseException | None = None  # a router has no engine thread that could die

    def close(self) -> None:
        self.session.close()
