"""Access control on the bus: who may serve, publish and call what, per identity and role (``gplab acl``).

Zenoh's ``access_control`` (1.x) on the orchestrator's router (and on a room's ``gplab router``)
filters what arrives from each remote identity: a TLS certificate's common name or a ``usrpwd`` user
name. :func:`lab_acl` writes one policy per identity of the lab (the orchestrator's aside), of deny
rules on the ingress flow:

* **everyone**: no queryable on (and no reply from) ``gplab/<lab>/orch/**``, no put on
  ``gplab/<lab>/events/**``. A forged queryable hears no request; nobody forges progress events.
* **users** (role ``user``): nothing under ``orch/lease``, ``orch/renew``, ``orch/complete``: they
  submit and cancel on ``orch/{submit,cancel}/<own identity>`` (not the bare or ``anonymous`` key,
  nor another listed identity's), and read their lab (status, trials, trial-data, models, workers,
  model-data). The orchestrator records who submitted each experiment and refuses anyone else's
  cancel, so ``bob`` cannot cancel ``alice``'s experiment.
* **workers and learners**: nothing under ``submit`` or ``cancel``; no ``status``, ``workers``,
  ``models``; no bare or ``anonymous`` lease key; and none of another listed identity's: ``w2`` may
  not query ``orch/complete/w1``, nor declare a liveliness token under ``alive/w1/`` (a worker's
  presence is ``alive/<identity>/<worker id>``; the orchestrator heeds a token only under the identity
  that registered the worker id, the first to lease under it). They read what the lease loop needs
  (``trials``, ``trial-data``, ``model-data``) and lease, renew and complete on
  ``orch/<endpoint>/<own identity>``, where the orchestrator binds each lease to the identity that
  took it and refuses any other's renewal or completion (:mod:`orchestrator.server.holders`). Users
  declare no liveliness tokens.
* **routers**, and identities without a role: the first rules only (a room's router forwards its
  workers' requests; its own copy of the file restricts the workers it accepts).

What the rules rest on, checked on loopback by ``tests/orchestrator/security/``: a denied query ends
at once without a reply; a rule matches the keys it *includes*, so a deny of ``orch/submit`` does not
cover a query on ``orch/*`` (the orchestrator therefore answers exact keys only, see
:func:`schemas.keys.caller`); deny wins over allow, and allow rules do nothing under the default
permission ``allow`` (kept, so local tools on loopback without credentials keep working); a subject
naming both a CN and a user matches only a link with both, so each subject names one; a link that
matches several subjects (a certificate *and* a user) gets what any of them allows: give each process
one credential, or the same name in both.

What it does not do yet: deny by default. An identity not listed is not restricted (``--certs``
lists every certificate in the lab's directory but the orchestrator's; write the file again when one
is issued), and a lease key naming no listed identity (a made-up name) is denied to nobody, which is
harmless: no honest worker holds a lease under it. A worker's role (sim or learner, its robot) is what
its descriptor says, not what its certificate's role says.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from orchestrator.security import certs
from orchestrator.security.identities import check_name, check_role
from schemas import keys

SERVE = "orch endpoints are the orchestrator's"
EVENTS = "events are the orchestrator's"
NO_WORK = "users take no work"
NO_RUNS = "workers run no experiments"
NO_PRESENCE = "users run no workers"
#: What a worker or a learner may not query (beside submit, cancel and other identities' lease keys).
READ_ENDPOINTS = ("status", "workers", "models")
WORKING_ROLES = ("worker", "learner")


def _named(entries: Iterable[str] | Mapping[str, str], kind: str) -> dict[str, str]:
    """Name -> role ("" when none) of ``NAME`` / ``NAME:ROLE`` entries or of a mapping; both checked."""
    pairs = entries.items() if isinstance(entries, Mapping) else (e.partition(":")[::2] for e in entries)
    out: dict[str, str] = {}
    for name, role in pairs:
        check_name(name, f"{kind} name")
        if role:
            check_role(role)
        if name == keys.ANONYMOUS:
            raise ValueError(f"{kind} name {name!r} is the identity of callers without credentials: choose another")
        if role == "orchestrator":
            raise ValueError(f"{kind} {name!r} has the orchestrator's role: the orchestrator is not restricted, "
                             "leave it out")
        if out.get(name, role) != role:
            raise ValueError(f"{kind} {name!r} is given two roles, {out[name]!r} and {role!r}")
        out[name] = role
    return out


def _unnamed(lab: str, endpoints: Iterable[str]) -> list[str]:
    """The bare and the ``anonymous`` keys of ``endpoints`` (a listed identity uses its own name)."""
    return [k for ep in endpoints for k in (keys.orch(lab, ep), keys.orch_as(lab, ep, keys.ANONYMOUS))]


def _deny(rule_id: str, messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "deny", "flows": ["ingress"], "messages": messages, "key_exprs": key_exprs}


def lab_acl(lab: str, cert_common_names: Iterable[str] | Mapping[str, str] = (),
            usernames: Iterable[str] | Mapping[str, str] = ()) -> dict[str, Any]:
    """The ``access_control`` section for the lab's routers (``--acl`` of the orchestrator and every router).

    Args:
        lab: The lab name (the key prefix ``gplab/<lab>/``).
        cert_common_names: The TLS identities to restrict, every one but the orchestrator's: names,
            ``NAME:ROLE`` entries or a mapping name -> role (:func:`lab_identities`).
        usernames: The ``usrpwd`` identities to restrict, in the same forms.

    An identity's role (``worker``, ``learner``, ``user``, ``router``) picks its rules; one without
    a role gets only the first two (no serving ``orch/**``, no events).

    Raises:
        ValueError: no identity to restrict (the section would do nothing), a name outside the name
            rules, an unknown role, the orchestrator's role, or one name given two roles.
    """
    by_kind = {"cert_common_names": _named(cert_common_names, "certificate"), "usernames": _named(usernames, "user")}
    roles: dict[str, str] = {}
    for named in by_kind.values():
        for name, role in named.items():
            known = roles.get(name, "")
            if known and role and known != role:
                raise ValueError(f"identity {name!r} is a {known} certificate and a {role} user: give it one role")
            roles[name] = known or role
    if not roles:
        raise ValueError("no identity to restrict: give the lab's certificates (--certs) or user names (--username)")
    root = keys.root(lab)
    rules = [_deny(SERVE, ["declare_queryable", "reply"], [f"{root}/orch/**"]),
             _deny(EVENTS, ["put", "delete"], [f"{root}/events/**"])]
    if "user" in roles.values():
        rules.append(_deny(NO_WORK, ["query"], [keys.orch_served(lab, ep) for ep in keys.LEASE_ENDPOINTS]
                           + _unnamed(lab, keys.OWNER_ENDPOINTS)))
        rules.append(_deny(NO_PRESENCE, ["liveliness_token"], [f"{root}/alive/**"]))
    if any(role in WORKING_ROLES for role in roles.values()):
        rules.append(_deny(NO_RUNS, ["query"], [keys.orch(lab, ep) for ep in READ_ENDPOINTS]
                           + [keys.orch_served(lab, ep) for ep in keys.OWNER_ENDPOINTS]
                           + _unnamed(lab, keys.LEASE_ENDPOINTS)))
    subjects, policies = [], []
    for name, role in sorted(roles.items()):
        own = [{"id": f"{name} ({kind})", kind: [name]} for kind, named in by_kind.items() if name in named]
        subjects += own
        mine = [SERVE, EVENTS]
        own_endpoints = {"user": keys.OWNER_ENDPOINTS, "worker": keys.LEASE_ENDPOINTS,
                         "learner": keys.LEASE_ENDPOINTS}.get(role, ())
        if own_endpoints:
            mine.append(NO_WORK if role == "user" else NO_RUNS)
            others = [keys.orch_as(lab, ep, other) for other in sorted(roles) if other != name
                      for ep in own_endpoints]
            if others:
                mine.append(f"the {'experiments' if role == 'user' else 'leases'} of others than {name}")
                rules.append(_deny(mine[-1], ["query"], others))
            if role == "user":
                mine.append(NO_PRESENCE)
            else:  # a worker's presence under its own name only
                mine.append(f"the presence of others than {name}")
                rules.append(_deny(mine[-1], ["liveliness_token"], [
                    f"{root}/alive/{who}/**" for who in [keys.ANONYMOUS, *sorted(roles)] if who != name]))
        policies.append({"id": f"{name} ({role or 'no role'})", "subjects": [s["id"] for s in own], "rules": mine})
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subjects,
            "policies": policies}


def lab_identities(cert_dir: Path) -> dict[str, str]:
    """Name -> role of every identity certificate in ``cert_dir`` but the orchestrator's (and the CA), by name."""
    out = {}
    for path in sorted(cert_dir.glob("*.pem")):
        if path.name == certs.CA_CERT or path.name.endswith("-key.pem"):
            continue
        ident = certs.identity(path.read_bytes())
        if ident.role and ident.role != "orchestrator":
            out[ident.name] = ident.role
    return out
