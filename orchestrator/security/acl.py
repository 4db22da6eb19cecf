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
* **routers** (``router``): a room's router forwards for the identities of its room and serves
  nothing. Its room is what ``rooms`` names (``gplab acl --room ROUTER=NAME[,NAME...]``), else every
  worker and learner of the lab and no user. On the way in: queries on exactly the keys its room's
  identities may query (each one's own bound keys, and their reads), their liveliness tokens
  (``alive/<name>/``, workers' and learners'), subscriptions to ``events/**`` when a user is in its
  room; on the way out: the orchestrator's queryable declarations on ``orch/**`` (without them a room
  reaches no endpoint), the replies to its room's queries and, to a room with users, the events.
  Nothing else, and explicitly (a deny, which wins over any allow, the loopback trust too) no
  queryable, reply, put or delete arriving from a router anywhere under ``gplab/<lab>/``: nothing
  behind a router serves, so a router that declares a queryable on ``gplab/<lab>/**`` hears no call
  and delays none. The chain of trust: the room's own copy of the rules binds each of its clients to
  its own keys (``w1`` queries only ``orch/lease/w1``), the orchestrator's copy binds the router to
  its room's keys. What an operator trusts a room router with: it may act as any identity of its
  room (lease, renew and complete their jobs, so forge or drop their results; declare their
  presence; submit and cancel as its users; read what they read) and may delay or drop their
  traffic, nothing beyond its room. Hence the default leaves users out (a router submits or cancels
  as a user only when the operator names the user in its room), and naming a room narrows a router
  to its own workers; the default is what a room of workers written before rooms existed needs.
* **the orchestrator** (``orchestrator``): anything (a room's router sees it as a remote link).
* **this host** (links on the loopback interface ``lo``): anything, so that local tools on the
  orchestrator's host (the CLI, a learner on ``tcp/127.0.0.1``) need no credentials; ``gplab acl
  --no-trust-loopback`` leaves this out (then a loopback link gets what its identity allows).
* identities without a role: nothing.

What the rules rest on, checked on loopback by ``tests/orchestrator/security/``: a denied query ends
at once without a reply; a query needs ``query`` allowed on the way in and ``reply`` on the way out,
a subscription ``declare_subscriber`` in and ``put`` out, a token ``liveliness_token`` in; a room's
router reaches the orchestrator's queryables only with ``declare_queryable`` allowed out to it (its
room's tokens and subscriptions arrive as declarations from it); a session's own queryables hear its
own queries (a rogue router hears itself, nobody else); a rule matches the keys it *includes*, so an
allow of ``orch/submit/alice`` does not cover a query on ``orch/*`` (the orchestrator answers exact
keys only, see :func:`schemas.keys.caller`) and a deny of ``orch/**`` does not cover a declaration
on ``gplab/<lab>/**`` (hence nothing allows a router to declare a queryable at all); deny wins over
allow; a subject naming both a CN and a user matches only a link with both, so each subject names
one; a link that matches several subjects (a certificate *and* a user) gets what any of them allows:
give each process one credential, or the same name in both. A ``usrpwd`` name is known only to the
side that accepts the link: a room's router knows the orchestrator's link by its certificate, so its
uplink is mutual TLS (with ``usrpwd`` only, its rules would deny the orchestrator everything).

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

#: Deny (for routers): no queryable, reply, put or delete arriving from a router, anywhere in the lab.
SERVE = "nothing behind a router serves or publishes"
#: Allow (to routers): the orchestrator's queryable declarations, so a room's router routes its calls.
ENDPOINTS_OUT = "the orchestrator's endpoints reach rooms"
ANYTHING = "anything in the lab"
FOLLOW = "users follow progress events"
FOLLOWED = "progress events reach users"
LOOPBACK = "this host (loopback)"
#: What a worker or a learner reads (beside its own lease keys).
WORKER_READS = tuple(e.name for e in (TRIALS, TRIAL_DATA, MODEL_DATA))
#: What a user reads (beside submit and cancel on its own keys).
USER_READS = tuple(e.name for e in (STATUS, TRIALS, TRIAL_DATA, MODEL_DATA, MODELS, WORKERS))
WORKING_ROLES = ("worker", "learner")
#: The roles a room's router may forward for (never another router's or the orchestrator's).
ROOM_ROLES = (*WORKING_ROLES, "user")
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


def _calls(lab: str, names: Iterable[str], roles: Mapping[str, str]) -> list[str]:
    """The keys ``names`` query: each one's own bound keys (a lease's, or submit and cancel), then the reads."""
    names = list(names)
    own = [keys.orch_as(lab, ep, n) for n in names
           for ep in (keys.OWNER_ENDPOINTS if roles[n] == "user" else keys.LEASE_ENDPOINTS)]
    reads = [*(USER_READS if any(roles[n] == "user" for n in names) else ()),
             *(WORKER_READS if any(roles[n] in WORKING_ROLES for n in names) else ())]
    return own + [keys.orch(lab, ep) for ep in dict.fromkeys(reads)]


def parse_rooms(entries: Iterable[str]) -> dict[str, list[str]]:
    """Router -> identities of ``ROUTER=NAME[,NAME...]`` entries (``gplab acl --room``, repeatable; merged)."""
    out: dict[str, list[str]] = {}
    for entry in entries:
        router, sep, names = entry.partition("=")
        members = [n.strip() for n in names.split(",") if n.strip()]
        if not sep or not router.strip() or not members:
            raise ValueError(f"--room {entry!r}: expected ROUTER=NAME[,NAME...] (the identities behind that router)")
        room = out.setdefault(router.strip(), [])
        room += [m for m in members if m not in room]
    return out


def _rooms(roles: Mapping[str, str], rooms: Mapping[str, Iterable[str]]) -> dict[str, list[str]]:
    """Router -> the identities it forwards for: its ``rooms`` entry, else every worker and learner."""
    out: dict[str, list[str]] = {}
    for router, members in rooms.items():
        if roles.get(router) != "router":
            raise ValueError(f"room {router!r}: {router!r} is not a router identity of the lab (its role: "
                             f"{roles.get(router) or 'not listed'})")
        out[router] = []
        for name in members:
            if roles.get(name) not in ROOM_ROLES:
                raise ValueError(f"room {router!r}: {name!r} is not a worker, learner or user identity of the lab "
                                 f"(its role: {roles.get(name) or 'not listed'}); a router forwards for those only")
            if name not in out[router]:
                out[router].append(name)
    working = [n for n, r in sorted(roles.items()) if r in WORKING_ROLES]
    return {n: sorted(out[n]) if n in out else working for n, r in roles.items() if r == "router"}


def lab_acl(lab: str, cert_common_names: Iterable[str] | Mapping[str, str] = (),
            usernames: Iterable[str] | Mapping[str, str] = (), trust_loopback: bool = True,
            rooms: Mapping[str, Iterable[str]] | None = None) -> dict[str, Any]:
    """The ``access_control`` section for the lab's routers (``--acl`` of the orchestrator and every router).

    Args:
        lab: The lab name (the key prefix ``gplab/<lab>/``).
        cert_common_names: The TLS identities of the lab, the orchestrator's too: names, ``NAME:ROLE``
            entries or a mapping name -> role (:func:`lab_identities`).
        usernames: The ``usrpwd`` identities, in the same forms.
        trust_loopback: Allow anything to links on the loopback interface (local tools without
            credentials); without it, a link on ``lo`` gets what its identity's role allows, like any.
        rooms: Router name -> the worker, learner and user identities behind it, whose calls it may
            forward (``gplab acl --room``). A router not named here forwards for every worker and
            learner, and for no user.

    An identity's role (``worker``, ``learner``, ``user``, ``router``, ``orchestrator``) picks what it
    is allowed; one without a role is allowed nothing, and so is every identity not listed.

    Raises:
        ValueError: no identity given (the section would let in nobody but this host), a name outside
            the name rules, an unknown role, one name given two roles, or a room whose router is not a
            router identity or that names an identity that is not a worker, learner or user.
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
    forwards = _rooms(roles, rooms or {})
    root = keys.root(lab)
    lab_keys = [f"{root}/**"]
    both = ["ingress", "egress"]
    rules = [_rule(SERVE, "deny", ["ingress"], ["declare_queryable", "reply", "put", "delete"], lab_keys),
             _rule(ENDPOINTS_OUT, "allow", ["egress"], ["declare_queryable"], [f"{root}/orch/**"]),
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
        mine = [ANYTHING] if role == "orchestrator" else []
        if role in ROOM_ROLES:
            mine = [f"{name} calls", f"{name} hears its replies"]
            calls = _calls(lab, [name], roles)
            rules += [_rule(mine[0], "allow", ["ingress"], ["query"], calls),
                      _rule(mine[1], "allow", ["egress"], ["reply"], calls)]
            if role == "user":
                mine += [FOLLOW, FOLLOWED]
            else:
                mine.append(f"{name} is present")
                rules.append(_rule(mine[-1], "allow", ["ingress"], ["liveliness_token"], [f"{root}/alive/{name}/**"]))
        elif role == "router":
            mine, room = [SERVE, ENDPOINTS_OUT], forwards[name]
            if room:
                calls = _calls(lab, room, roles)
                mine += [f"{name} calls for its room", f"{name} hears its room's replies"]
                rules += [_rule(mine[-2], "allow", ["ingress"], ["query"], calls),
                          _rule(mine[-1], "allow", ["egress"], ["reply"], calls)]
            present = [f"{root}/alive/{n}/**" for n in room if roles[n] in WORKING_ROLES]
            if present:
                mine.append(f"{name} forwards its room's presence")
                rules.append(_rule(mine[-1], "allow", ["ingress"], ["liveliness_token"], present))
            if any(roles[n] == "user" for n in room):
                mine += [FOLLOW, FOLLOWED]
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
