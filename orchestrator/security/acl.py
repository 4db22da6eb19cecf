"""Access control on the bus: only the orchestrator serves ``orch/*`` and publishes events.

Zenoh's ``access_control`` (1.x) on the orchestrator's router (and on a room's ``gplab router``)
filters what arrives from each remote identity: a TLS certificate's common name or a ``usrpwd`` user
name. :func:`lab_acl` denies every identity of the lab but the orchestrator two things, whatever its
role: declaring a queryable on (or replying on) ``gplab/<lab>/orch/**``, and putting on
``gplab/<lab>/events/**``. A forged queryable then receives no query and cannot delay or answer
anyone's request, and nobody can forge progress events. The orchestrator's own declarations are
local to its router and pass.

What it does not do yet: bind a lease to the identity that took it (a holder of a worker's
certificate can still complete another worker's lease if it learns the lease id), nor restrict what
each role may call. Rules apply to the identities listed: list every one (``--certs`` lists every
certificate in the lab's directory but the orchestrator's); one not listed is not restricted.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from orchestrator.security import certs

NOT_ORCHESTRATOR = "not the orchestrator"


def lab_acl(lab: str, cert_common_names: Iterable[str] = (), usernames: Iterable[str] = ()) -> dict[str, Any]:
    """The ``access_control`` section for the lab's routers.

    Args:
        lab: The lab name (the key prefix ``gplab/<lab>/``).
        cert_common_names: The TLS identities to restrict: every one but the orchestrator's.
        usernames: The ``usrpwd`` identities to restrict.

    Raises:
        ValueError: no identity to restrict (the section would do nothing).
    """
    cns, users = sorted(set(cert_common_names)), sorted(set(usernames))
    if not cns and not users:
        raise ValueError("no identity to restrict: give the lab's certificates (--certs) or user names (--username)")
    subject: dict[str, Any] = {"id": NOT_ORCHESTRATOR}
    if cns:
        subject["cert_common_names"] = cns
    if users:
        subject["usernames"] = users
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": [
            {"id": "orch endpoints are the orchestrator's", "permission": "deny", "flows": ["ingress"],
             "messages": ["declare_queryable", "reply"], "key_exprs": [f"gplab/{lab}/orch/**"]},
            {"id": "events are the orchestrator's", "permission": "deny", "flows": ["ingress"],
             "messages": ["put", "delete"], "key_exprs": [f"gplab/{lab}/events/**"]},
        ],
        "subjects": [subject],
        "policies": [{"id": "only the orchestrator serves", "subjects": [NOT_ORCHESTRATOR],
                      "rules": ["orch endpoints are the orchestrator's", "events are the orchestrator's"]}],
    }


def lab_identities(cert_dir: Path) -> list[str]:
    """The common names of every identity certificate in ``cert_dir`` but the orchestrator's (and the CA)."""
    out = []
    for path in sorted(cert_dir.glob("*.pem")):
        if path.name == certs.CA_CERT or path.name.endswith("-key.pem"):
            continue
        ident = certs.identity(path.read_bytes())
        if ident.role and ident.role != "orchestrator":
            out.append(ident.name)
    return out
