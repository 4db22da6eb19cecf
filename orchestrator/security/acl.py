"""Access control on the bus: who may serve, publish and call what, per identity and role (``gplab acl``).

Zenoh's ``access_control`` (1.x) on the orchestrator's router (and on a room's ``gplab router``)
filters what arrives from and goes to each remote identity: a TLS certificate's common name or a
``usrpwd`` user name. :func:`lab_acl` writes rules that **deny by default**: a link is allowed only
what its identity's role allows, and an identity the file does not list (a certificate issued after
it was written) may do nothing. The roles:

* **workers and learners** (``worker``, ``learner``): query, and hear the replies on, their own lease
  keys ``orch/{lease,renew,complete}/<own identity>`` and the reads the lease loop needs
  (``trials``, ``trial-data``, ``model-data``); declare liveliness tokens under
  ``alive/<own identity>/`` only. Nothing else: no submit, cancel, status; no other identity's keys
  (``w2`` gets no answer on ``orch/complete/w1``); no puts, subscriptions or queryables. The
  orchestrator binds each lease to the identity that took it and each worker id to the first
  identity that leased under it, and heeds a worker's token only under that identity
  (:mod:`orchestrator.server.registry`).
* **users** (``user``): submit and cancel on ``orch/{submit,cancel}/<own identity>`` (the
  orchestrator records who submitted each experiment and refuses anyone else's cancel, so ``bob``
  cannot cancel ``alice``'s), read their lab (``status``, ``trials``, ``trial-data``,
  ``model-data``, ``models``, ``workers``) and follow its progress events (subscribe to
  ``events/**``). No leases, no liveliness tokens, no puts.
* **routers** (``router``): anything on ``gplab/<lab>/**`` in both directions (a room's router
  forwards its workers' calls and the orchestrator's declarations; its own copy of the file restricts
  the workers it accepts), but no queryable on (and no reply from) ``orch/**`` and no put on
  ``events/**`` arriving from it.
* **the orchestrator** (``orchestrator``): anything (a room's router sees it as a remote link).
* **this host** (links on the loopback interface ``lo``): anything, so that local tools on the
  orchestrator's host (the CLI, a learner on ``tcp/127.0.0.1``) need no credentials; ``gplab acl
  --no-trust-loopback`` leaves this out (then a loopback link gets what its identity allows).
* identities without a role: nothing.

What the rules rest on, checked on loopback by ``tests/orchestrator/security/``: a denied query ends
at once without a reply; a query needs ``query`` allowed on the way in and ``reply`` on the way out,
a subscription ``declare_subscriber`` in and ``put`` out, a token ``liveliness_token`` in; behind a
router the declarations travel too (``declare_queryable``, ``declare_subscriber``), which is why a
router may do anything but serve and publish; a rule matches the keys it *includes*, so an allow of
``orch/submit/alice`` does not cover a query on ``orch/*`` (the orchestrator answers exact keys only,
see :func:`schemas.keys.caller`); deny wins over allow; a subject naming both a CN and a user
matches only a link with both, so each subject names one; a link that matches several subjects (a
certificate *and* a user) gets what any of them allows: give each process one credential, or the
same name in both.

A job's kind follows the role of the identity that leases it, not the worker's descriptor: the
orchestrator reads identity -> role from its ``--acl`` file (:func:`acl_file_roles`) and refuses
(``forbidden``) a ``worker`` identity's lease as a learner and a ``learner`` identity's as a sim worker
(:meth:`orchestrator.server.registry.WorkerRegistry.check_role`); an identity the file does not name
(a loopback tool when loopback is trusted, ``anonymous``) leases as its descriptor says, as does every
caller of a lab run without ``--acl``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from orchestrator.security import ROLES, certs
from orchestrator.security.identities import check_name, check_role
from schemas import keys
from schemas.endpoints import MODEL_DATA, MODELS, STATUS, TRIAL_DATA, TRIALS, WORKERS

SERVE = "orch endpoints are the orchestrator's"
EVENTS = "events are the orchestrator's"
ANYTHING = "anything in the lab"
FOLLOW = "users follow progress events"
FOLLOWED = "progress events reach users"
LOOPBACK = "this host (loopback)"
#: What a worker or a learner reads (beside its own lease keys).
WORKER_READS = tuple(e.name for e in (TRIALS, TRIAL_DATA, MODEL_DATA))
#: What a user reads (beside submit and cancel on its own keys).
USER_READS = tuple(e.name for e in (STATUS, TRIALS, TRIAL_DATA, MODEL_DATA, MODELS, WORKERS))
WORKING_ROLES = ("worker", "learner")
#: Every message kind Zenoh's access control knows (1.x).
MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
            "declare_liveliness_subscriber", "liveliness_query"]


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
        if out.get(name, role) != role:
            raise ValueError(f"{kind} {name!r} is given two roles, {out[name]!r} and {role!r}")
        out[name] = role
    return out


def _rule(rule_id: str, permission: str, flows: list[str], messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": permission, "flows": flows, "messages": messages, "key_exprs": key_exprs}


def lab_acl(lab: str, cert_common_names: Iterable[str] | Mapping[str, str] = (),
            usernames: Iterable[str] | Mapping[str, str] = (), trust_loopback: bool = True) -> dict[str, Any]:
    """The ``access_control`` section for the lab's routers (``--acl`` of the orchestrator and every router).

    Args:
        lab: The lab name (the key prefix ``gplab/<lab>/``).
        cert_common_names: The TLS identities of the lab, the orchestrator's too: names, ``NAME:ROLE``
            entries or a mapping name -> role (:func:`lab_identities`).
        usernames: The ``usrpwd`` identities, in the same forms.
        trust_loopback: Allow anything to links on the loopback interface (local tools without
            credentials); without it, a link on ``lo`` gets what its identity's role allows, like any.

    An identity's role (``worker``, ``learner``, ``user``, ``router``, ``orchestrator``) picks what it
    is allowed; one without a role is allowed nothing, and so is every identity not listed.

    Raises:
        ValueError: no identity given (the section would let in nobody but this host), a name outside
            the name rules, an unknown role, or one name given two roles.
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
        raise ValueError("no identity given: give the lab's certificates (--certs) or user names (--username)")
    root = keys.root(lab)
    lab_keys = [f"{root}/**"]
    both = ["ingress", "egress"]
    rules = [_rule(SERVE, "deny", ["ingress"], ["declare_queryable", "reply"], [f"{root}/orch/**"]),
             _rule(EVENTS, "deny", ["ingress"], ["put", "delete"], [f"{root}/events/**"]),
             _rule(ANYTHING, "allow", both, MESSAGES, lab_keys)]
    if "user" in roles.values():
        rules += [_rule(FOLLOW, "allow", ["ingress"], ["declare_subscriber"], [f"{root}/events/**"]),
                  _rule(FOLLOWED, "allow", ["egress"], ["put"], [f"{root}/events/**"])]
    subjects: list[dict[str, Any]] = [{"id": LOOPBACK, "interfaces": ["lo"]}] if trust_loopback else []
    policies: list[dict[str, Any]] = [{"id": LOOPBACK, "subjects": [LOOPBACK], "rules": [ANYTHING]}] \
        if trust_loopback else []
    for name, role in sorted(roles.items()):
        own = [{"id": f"{name} ({kind})", kind: [name]} for kind, named in by_kind.items() if name in named]
        subjects += own
        mine = {"orchestrator": [ANYTHING], "router": [SERVE, EVENTS, ANYTHING]}.get(role, [])
        if role in WORKING_ROLES or role == "user":
            if role == "user":
                calls = [keys.orch_as(lab, ep, name) for ep in keys.OWNER_ENDPOINTS] + [
                    keys.orch(lab, ep) for ep in USER_READS]
            else:
                calls = [keys.orch_as(lab, ep, name) for ep in keys.LEASE_ENDPOINTS] + [
                    keys.orch(lab, ep) for ep in WORKER_READS]
            mine = [f"{name} calls", f"{name} hears its replies"]
            rules += [_rule(mine[0], "allow", ["ingress"], ["query"], calls),
                      _rule(mine[1], "allow", ["egress"], ["reply"], calls)]
            if role == "user":
                mine += [FOLLOW, FOLLOWED]
            else:
                mine.append(f"{name} is present")
                rules.append(_rule(mine[-1], "allow", ["ingress"], ["liveliness_token"], [f"{root}/alive/{name}/**"]))
        policies.append({"id": f"{name} ({role or 'no role'})", "subjects": [s["id"] for s in own], "rules": mine})
    policies = [p for p in policies if p["rules"]]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def lab_identities(cert_dir: Path) -> dict[str, str]:
    """Name -> role of every identity certificate in ``cert_dir`` (not the CA), by name."""
    out = {}
    for path in sorted(cert_dir.glob("*.pem")):
        if path.name == certs.CA_CERT or path.name.endswith("-key.pem"):
            continue
        ident = certs.identity(path.read_bytes())
        if ident.role:
            out[ident.name] = ident.role
    return out


def identity_roles(section: Mapping[str, Any], source: str = "the access_control section") -> dict[str, str]:
    """Identity -> role of every identity an ``access_control`` section written by :func:`lab_acl` names.

    The roles are read from the policy ids, ``"NAME (ROLE)"``, where ``ROLE`` is one of the lab's roles
    (:data:`orchestrator.security.ROLES`); other policies (this host's, hand-written ones) name no
    identity. The orchestrator reads them from its ``--acl`` file and binds a job's kind to the role of
    the identity that leases it (a ``worker`` takes rollouts, a ``learner`` learn jobs; see
    :mod:`orchestrator.server.registry`).

    Args:
        section: The section (the JSON of ``gplab acl``).
        source: What to call it in an error (the file's name).

    Raises:
        ValueError: the section has no list of policies, or it gives one identity two roles.
    """
    policies = section.get("policies")
    if not isinstance(policies, list):
        raise ValueError(f"{source}: expected a list of policies (write it with `gplab acl`)")
    out: dict[str, str] = {}
    for policy in policies:
        pid = policy.get("id") if isinstance(policy, Mapping) else None
        name, sep, rest = pid.rpartition(" (") if isinstance(pid, str) else ("", "", "")
        role = rest[:-1] if rest.endswith(")") else ""
        if not sep or role not in ROLES:
            continue
        try:
            check_name(name, "identity")
        except ValueError:
            continue
        if out.get(name, role) != role:
            raise ValueError(f"{source}: identity {name!r} has two roles, {out[name]!r} and {role!r}")
        out[name] = role
    return out


def acl_file_roles(path: str | Path) -> dict[str, str]:
    """:func:`identity_roles` of the ``--acl`` file at ``path`` (JSON, as ``gplab acl`` writes it).

    Raises:
        ValueError: the file cannot be read or is not such a section.
    """
    try:
        section = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ValueError(f"--acl {path}: {e}") from None
    if not isinstance(section, Mapping):
        raise ValueError(f"--acl {path}: expected an access_control section (write it with `gplab acl`)")
    return identity_roles(section, f"--acl {path}")
