"""A room router forwards for its room and serves nothing: real Zenoh on loopback, mutual TLS with one certificate
per identity, the rules of `gplab acl` on the orchestrator and on the room's router, loopback not trusted.

``room`` (a `gplab router`) forwards for ``w1``, ``l1`` and ``alice``, who know only it; ``rogue`` is a second
router identity, assigned ``w2`` only, connected straight to the orchestrator. The rogue declares queryables on the
whole lab (and on every key) that hold every query and never reply: they hear no call, and every call is answered at
once by the real orchestrator (not at its timeout). From a second session with its certificate it queries alice's
cancel, w1's completion and a user's read: no answer, at once, nothing changed; its own room's lease key is
answered. It declares w1's presence: not seen. Through ``room`` the experiment runs as ever: alice submits and
follows its events, l1 and w1 lease, renew and complete, w1's presence reaches the orchestrator.
"""

from __future__ import annotations

import base64
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

from orchestrator.client.bus import Client, config_identity, query
from orchestrator.router import Router
from orchestrator.security import certs
from orchestrator.security.acl import lab_acl
from orchestrator.server.daemon import Orchestrator
from schemas import keys
from schemas.endpoints import COMPLETE, LEASE, RENEW, STATUS, SUBMIT, TRIAL_DATA, encode
from schemas.errors import UnavailableError
from schemas.messages import (
    CancelRequest,
    Completion,
    LeaseRequest,
    ProgressEvent,
    Proposal,
    RenewRequest,
    StatusRequest,
    SubmitRequest,
    TrialDataRequest,
    TrialResult,
    WorkerDescriptor,
)
from schemas.specs import RandomPolicySpec, TrialSpec
from tests.helpers.ports import free_port
from tests.helpers.specs import make_spec
from tests.helpers.trial_files import file_for

LAB = keys.DEFAULT_LAB
ROLES = {"orchestrator": "orchestrator", "room": "router", "rogue": "router", "w1": "worker", "w2": "worker",
         "l1": "learner", "alice": "user", "bob": "user"}
ROOMS = {"room": ["w1", "l1", "alice"], "rogue": ["w2"]}
SIM = WorkerDescriptor(worker_id="sim-of-w1", role="sim", robot="cartpole")
LEARN = WorkerDescriptor(worker_id="learn-of-l1", role="learner")
DONE = TrialResult(total_cost=1.5, success=False, steps=10, interaction_s=1.0)
REAL = file_for(DONE, seed=2)  # a real trial file: the orchestrator checks its records before it stores it


def tls(d: Path, name: str, listen: bool) -> dict[str, Any]:
    """transport/link/tls as deploy/zenoh/*.json5 write it, with certificate ``name`` of ``d`` both ways."""
    out = {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True, "verify_name_on_connect": True,
           "connect_private_key": str(d / f"{name}-key.pem"), "connect_certificate": str(d / f"{name}.pem")}
    if listen:
        out |= {"listen_private_key": str(d / f"{name}-key.pem"), "listen_certificate": str(d / f"{name}.pem")}
    return {"transport": {"link": {"tls": out}}, "scouting": {"multicast": {"enabled": False}}}


def client(d: Path, name: str, endpoint: str) -> Client:
    body = {"mode": "client", "connect": {"endpoints": [endpoint]}, **tls(d, name, listen=False)}
    conf = zenoh.Config.from_json5(json.dumps(body))
    identity = config_identity(conf)
    assert identity == name
    return Client(zenoh.open(conf), LAB, timeout=5.0, identity=identity)


@dataclass
class Lab:
    clients: dict[str, Client]
    rogue: zenoh.Session  # a router-mode session with the rogue router's certificate, on the orchestrator
    rogue_calls: zenoh.Session  # a second session with that certificate, for its own queries


def served(c: Client) -> None:
    deadline = time.monotonic() + 20
    while True:
        try:
            c.call(STATUS, StatusRequest(), timeout=2.0)
            return
        except UnavailableError:
            assert time.monotonic() < deadline, "the orchestrator never answered through this link"
            time.sleep(0.1)


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[Lab]:
    d = tmp_path / "tls"
    certs.init_ca(d, LAB)
    for name, role in ROLES.items():
        certs.issue(d, name, role)  # the orchestrator and routers: SANs localhost and 127.0.0.1 too
    acl = tmp_path / "acl.json"
    acl.write_text(json.dumps(lab_acl(LAB, ROLES, trust_loopback=False, rooms=ROOMS)))
    orch_ep, room_ep = f"tls/localhost:{free_port()}", f"tls/localhost:{free_port()}"
    for name in ("orchestrator", "room"):
        (tmp_path / f"{name}.json5").write_text(json.dumps(tls(d, name, True)))
    orch = Orchestrator(tmp_path / "data", listen=[orch_ep], lab=LAB, zenoh_config=str(tmp_path / "orchestrator.json5"),
                        monitor=False, lease_ttl_s=30.0, acl_file=str(acl)).start()
    room = rogue = None
    clients: dict[str, Client] = {}
    try:
        room = Router(listen=[room_ep], connect=[orch_ep], config_file=str(tmp_path / "room.json5"), acl_file=str(acl))
        rogue = zenoh.open(zenoh.Config.from_json5(json.dumps({
            "mode": "router", "listen": {"endpoints": [f"tls/localhost:{free_port()}"]},
            "connect": {"endpoints": [orch_ep]}, **tls(d, "rogue", True)})))
        for name in ("w1", "l1", "alice"):  # the room knows only its router
            clients[name] = client(d, name, room_ep)
        for name in ("orchestrator", "bob", "rogue"):
            clients[name] = client(d, name, orch_ep)
        served(clients["bob"])
        served(clients["alice"])
        yield Lab(clients, rogue, clients["rogue"].session)
    finally:
        for c in clients.values():
            c.close()
        for s in (rogue, room):
            if s is not None:
                s.close()
        orch.close()


def unanswered(s: zenoh.Session, key: str, body: bytes) -> float:
    """Seconds until a query the access rules deny ends: no answer, at once."""
    t0 = time.monotonic()
    with pytest.raises(UnavailableError, match="nothing serves it for this caller"):
        query(s, key, body, timeout=5.0)
    return time.monotonic() - t0


def timed(c: Client, endpoint: Any, body: Any) -> Any:
    """A call answered well within its 5 s timeout (one held by a queryable that never replies would run to it)."""
    t0 = time.monotonic()
    reply = c.call(endpoint, body)
    assert time.monotonic() - t0 < 3.0, f"{endpoint.name} took {time.monotonic() - t0:.2f} s"
    return reply


def tokens(c: Client) -> set[str]:
    return {str(r.ok.key_expr) for r in c.session.liveliness().get(keys.alive_all(LAB), timeout=2.0)
            if r.ok is not None}


@pytest.mark.integration
def test_a_router_serves_nothing_and_calls_for_its_own_room_only(lab: Lab) -> None:
    c, rogue, calls = lab.clients, lab.rogue, lab.rogue_calls
    alice, bob, w1, l1 = c["alice"], c["bob"], c["w1"], c["l1"]
    held: list[zenoh.Query] = []  # a query stays open while its object lives: these are never answered
    fakes = [rogue.declare_queryable(k, held.append) for k in (f"{keys.root(LAB)}/**", "**")]
    events: list[ProgressEvent] = []
    sub = alice.session.declare_subscriber(keys.events_all(LAB), lambda s: events.append(
        ProgressEvent.model_validate_json(s.payload.to_bytes())))
    time.sleep(0.5)  # time for the declarations to travel (where the rules let them)
    rogue.put(keys.events(LAB, "forged"), b'{"kind": "trial_done"}')

    # every call reaches the orchestrator, and only it, and is answered at once
    assert timed(bob, STATUS, StatusRequest()).experiments == []
    exp = timed(alice, SUBMIT, SubmitRequest(spec=make_spec(budget={"max_trials": 1}))).experiment_id
    learn = timed(l1, LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease
    assert learn is not None
    proposal = Proposal(iteration=0, trials=[TrialSpec(policy=RandomPolicySpec(), seed=0)])
    assert timed(l1, COMPLETE, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                          proposal=proposal)).accepted
    presence = w1.declare_presence(SIM.worker_id)
    lease = timed(w1, LEASE, LeaseRequest(worker=SIM, wait_s=0)).lease
    assert lease is not None and lease.job.kind == "rollout"
    assert held == []  # the fake queryables heard none of these calls (nor their lease ids)

    # the rogue router calls as identities it does not forward for: no answer, at once
    renew = RenewRequest(lease_id=lease.lease_id, worker_id=SIM.worker_id)
    forged = Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done", result=DONE,
                        mcap_b64=base64.b64encode(file_for(DONE, seed=1)).decode())
    denied = ((keys.orch_as(LAB, "cancel", "alice"), encode(CancelRequest(experiment_id=exp))),
              (keys.orch_as(LAB, "complete", "w1"), encode(forged)),
              (keys.orch_as(LAB, "renew", "w1"), encode(renew)),
              (keys.orch(LAB, "complete"), encode(forged)),
              (keys.orch(LAB, "status"), encode(StatusRequest())),  # its room has no user
              (f"{keys.root(LAB)}/orch/*", encode(StatusRequest())))
    for key, body in denied:
        assert unanswered(calls, key, body) < 2.0, key
    (st,) = bob.call(STATUS, StatusRequest(experiment_id=exp)).experiments
    assert (st.state, st.trials_done, st.trials_running) == ("running", 0, 1)  # not cancelled, nothing forged
    ask = LeaseRequest(worker=WorkerDescriptor(worker_id="sim-of-w2", role="sim", robot="cartpole"), wait_s=0)
    assert LEASE.decode_reply(query(calls, keys.orch_as(LAB, "lease", "w2"), encode(ask))).lease is None  # its own
    forged_presence = rogue.liveliness().declare_token(keys.alive(LAB, SIM.worker_id, "w1"))
    own_presence = rogue.liveliness().declare_token(keys.alive(LAB, "sim-of-w2", "w2"))

    # the room's worker goes on through its router: renews, completes once, its presence seen
    assert timed(w1, RENEW, renew).ttl_s > 0
    ack = timed(w1, COMPLETE, forged.model_copy(update={"mcap_b64": base64.b64encode(REAL).decode()}))
    assert ack.accepted and not ack.duplicate
    (st,) = timed(alice, STATUS, StatusRequest(experiment_id=exp)).experiments
    assert (st.state, st.trials_done, st.owner) == ("done", 1, "alice")
    assert timed(alice, TRIAL_DATA, TrialDataRequest(experiment_id=exp, index=0)) == REAL
    deadline = time.monotonic() + 5
    want = {keys.alive(LAB, SIM.worker_id, "w1"), keys.alive(LAB, "sim-of-w2", "w2")}
    while not want <= (seen := tokens(c["orchestrator"])) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert want <= seen
    presence.undeclare()  # w1's own token goes; the rogue's forgery of it never arrived, so the key is gone
    deadline = time.monotonic() + 5
    while keys.alive(LAB, SIM.worker_id, "w1") in tokens(c["orchestrator"]) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert keys.alive(LAB, SIM.worker_id, "w1") not in tokens(c["orchestrator"])
    assert held == []
    deadline = time.monotonic() + 5
    while not any(e.kind == "finished" for e in events) and time.monotonic() < deadline:
        time.sleep(0.1)  # events travel on their own, after the reply that said done
    assert {e.experiment_id for e in events} == {exp}  # the orchestrator's events, no forged one
    decls: list[Any] = [*fakes, sub, forged_presence, own_presence]
    for decl in decls:
        decl.undeclare()

