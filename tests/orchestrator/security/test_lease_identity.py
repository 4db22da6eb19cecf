"""A lease is bound to the identity that took it: real Zenoh on loopback, usrpwd identities, with and without the
rules of `gplab acl`.

With the rules, worker w2 gets no answer on w1's keys (``orch/complete/w1``), a user cannot lease and a worker
cannot submit. With or without them, the orchestrator refuses w2's renewal and completion of w1's lease sent on
w2's own key (identity mismatch), nothing of it is kept, and w1's own completion is then counted once; and bob
cannot cancel alice's experiment (no answer on ``orch/cancel/alice``, refused on his own key).
"""

from __future__ import annotations

import base64
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import cast

import pytest
import zenoh

from orchestrator.client.bus import Client, call, client_config, config_identity, query
from orchestrator.security import certs
from orchestrator.server.daemon import Orchestrator
from schemas import keys
from schemas.endpoints import CANCEL, COMPLETE, LEASE, RENEW, STATUS, SUBMIT, TRIAL_DATA, WORKERS, encode
from schemas.errors import ForbiddenError, SpecError, StaleLeaseError, UnavailableError
from schemas.messages import (
    CancelRequest,
    Completion,
    LeaseRequest,
    Proposal,
    RenewRequest,
    StatusRequest,
    SubmitRequest,
    TrialDataRequest,
    TrialResult,
    WorkerDescriptor,
    WorkersRequest,
)
from schemas.specs import RandomPolicySpec, TrialSpec
from tests.helpers.ports import free_port
from tests.helpers.specs import make_spec
from tests.helpers.trial_files import file_for

LAB = keys.DEFAULT_LAB
USERS = {"orchestrator": "o-secret", "w1": "w1-secret", "w2": "w2-secret", "l1": "l1-secret",
         "alice": "a-secret", "bob": "b-secret"}
ROLES = {"w1": "worker", "w2": "worker", "l1": "learner", "alice": "user", "bob": "user"}
SIM = WorkerDescriptor(worker_id="sim-of-w1", role="sim", robot="cartpole")
LEARN = WorkerDescriptor(worker_id="learn-of-l1", role="learner")
DONE = TrialResult(total_cost=1.5, success=False, steps=10, interaction_s=1.0)


def user_config(endpoint: str, user: str) -> zenoh.Config:
    conf = client_config([endpoint])
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": USERS[user]}))
    return conf


def test_a_process_is_known_by_its_certificate_its_user_or_as_anonymous(tmp_path: Path) -> None:
    assert config_identity(client_config(["tcp/127.0.0.1:7447"])) == keys.ANONYMOUS
    assert config_identity(user_config("tcp/127.0.0.1:7447", "w2")) == "w2"
    d = tmp_path / "tls"
    certs.init_ca(d, "mylab")
    certs.issue(d, "w1", "worker")
    conf = client_config(["tls/127.0.0.1:7448"])
    tls = {"root_ca_certificate": str(d / "ca.pem"), "connect_certificate": str(d / "w1.pem"),
           "connect_private_key": str(d / "w1-key.pem"), "enable_mtls": True}
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": "w2", "password": "x"}))
    assert config_identity(conf) == "w1"  # the certificate's CN: what the access rules see first
    conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(d / "gone.pem")))
    with pytest.raises(ValueError, match=r"cannot read this process.s certificate .*gone\.pem"):
        config_identity(conf)
    conf.insert_json5("transport/link/tls/enable_mtls", "false")  # no client certificate is shown: the user's name
    assert config_identity(conf) == "w2"
    conf.insert_json5("transport/auth/usrpwd/user", json.dumps("bad name"))
    assert config_identity(conf) == "bad name"  # the CLI's calls need no identity; a lease key refuses it
    with pytest.raises(ValueError, match="identity 'bad name' is not allowed"):
        call(cast(zenoh.Session, None), LAB, LEASE, LeaseRequest(worker=SIM), identity="bad name")


@pytest.fixture(params=[True, False], ids=["with-acl", "without-acl"])
def lab(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[dict[str, Client], bool]]:
    from orchestrator.security.acl import lab_acl

    (tmp_path / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    conf = tmp_path / "orch.json5"
    conf.write_text(json.dumps({"transport": {"auth": {"usrpwd": {
        "user": "orchestrator", "password": USERS["orchestrator"], "dictionary_file": str(tmp_path / "users.txt")}}}}))
    acl = tmp_path / "acl.json"
    acl.write_text(json.dumps(lab_acl(LAB, usernames=[f"{u}:{r}" for u, r in ROLES.items()]
                                      + ["orchestrator:orchestrator"], trust_loopback=False)))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    switch = sys.getswitchinterval()
    orch = Orchestrator(tmp_path / "data", listen=[endpoint], lab=LAB, zenoh_config=str(conf), monitor=False,
                        lease_ttl_s=30.0, acl_file=str(acl) if request.param else None).start()
    clients: dict[str, Client] = {}
    try:
        for user in [*ROLES, "orchestrator"]:  # the orchestrator's own name: allowed anything (it watches)
            conf_of = user_config(endpoint, user)
            clients[user] = Client(zenoh.open(conf_of), LAB, timeout=5.0, identity=config_identity(conf_of))
        deadline = time.monotonic() + 20
        while True:
            try:
                clients["alice"].call(STATUS, StatusRequest(), timeout=2.0)
                break
            except UnavailableError:
                assert time.monotonic() < deadline
                time.sleep(0.1)
        yield clients, request.param
    finally:
        for c in clients.values():
            c.close()
        orch.close()
        sys.setswitchinterval(switch)


def unanswered(c: Client, key: str, body: bytes) -> float:
    """Seconds until a query the access rules deny ends: it gets no answer, at once."""
    t0 = time.monotonic()
    with pytest.raises(UnavailableError, match="nothing serves it for this caller"):
        query(c.session, key, body, timeout=5.0)
    return time.monotonic() - t0


@pytest.mark.integration
def test_only_the_identity_that_took_a_lease_renews_and_completes_it(lab: tuple[dict[str, Client], bool]) -> None:
    clients, with_acl = lab
    alice, w1, w2, l1 = clients["alice"], clients["w1"], clients["w2"], clients["l1"]
    assert (w1.identity, w2.identity, alice.identity) == ("w1", "w2", "alice")
    exp = alice.call(SUBMIT, SubmitRequest(spec=make_spec(budget={"max_trials": 1}))).experiment_id
    learn = l1.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease
    assert learn is not None
    proposal = Proposal(iteration=0, trials=[TrialSpec(policy=RandomPolicySpec(), seed=0)])
    assert l1.call(COMPLETE, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                        proposal=proposal)).accepted
    lease = w1.call(LEASE, LeaseRequest(worker=SIM, wait_s=0)).lease
    assert lease is not None and lease.job.kind == "rollout"

    # w2 knows w1's lease id and worker id, and forges a result with a trial file
    renew = RenewRequest(lease_id=lease.lease_id, worker_id=SIM.worker_id)
    forged = Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done", result=DONE,
                        mcap_b64=base64.b64encode(file_for(DONE, seed=1)).decode())
    if with_acl:  # w1's keys are not w2's to query: no answer, at once
        assert unanswered(w2, keys.orch_as(LAB, "complete", "w1"), encode(forged)) < 2.0
        assert unanswered(w2, keys.orch_as(LAB, "renew", "w1"), encode(renew)) < 2.0
        assert unanswered(w2, keys.orch(LAB, "complete"), encode(forged)) < 2.0  # nor the bare, anonymous key
    refused = f"lease {lease.lease_id} was taken by identity 'w1', not 'w2': its %s is refused and nothing changed"
    with pytest.raises(StaleLeaseError, match=refused % "renewal"):
        w2.call(RENEW, renew)
    with pytest.raises(StaleLeaseError, match=refused % "completion"):
        w2.call(COMPLETE, forged)
    (st,) = alice.call(STATUS, StatusRequest(experiment_id=exp)).experiments
    assert (st.trials_done, st.trials_running) == (0, 1)  # nothing of the forgery was kept

    # the holder renews and completes as ever, once
    assert w1.call(RENEW, renew).ttl_s > 0
    real = forged.model_copy(update={"mcap_b64": base64.b64encode(file_for(DONE, seed=2)).decode()})
    ack = w1.call(COMPLETE, real)
    assert ack.accepted and not ack.duplicate
    assert w1.call(COMPLETE, real).duplicate
    with pytest.raises(StaleLeaseError, match="taken by identity 'w1', not 'w2'"):
        w2.call(COMPLETE, forged)  # not even as a duplicate
    (st,) = alice.call(STATUS, StatusRequest(experiment_id=exp)).experiments
    assert (st.trials_done, st.state) == (1, "done")
    assert alice.call(TRIAL_DATA, TrialDataRequest(experiment_id=exp, index=0)) == file_for(DONE, seed=2)


@pytest.mark.integration
def test_users_do_not_lease_workers_do_not_submit_and_bad_keys_are_refused(
        lab: tuple[dict[str, Client], bool]) -> None:
    clients, with_acl = lab
    alice, w1, w2 = clients["alice"], clients["w1"], clients["w2"]
    ask = encode(LeaseRequest(worker=SIM, wait_s=0))
    spec = encode(SubmitRequest(spec=make_spec()))
    if with_acl:
        assert unanswered(alice, keys.orch_as(LAB, "lease", "alice"), ask) < 2.0
        assert unanswered(alice, keys.orch(LAB, "lease"), ask) < 2.0
        assert unanswered(w2, keys.orch(LAB, "submit"), spec) < 2.0
        assert unanswered(w2, keys.orch_as(LAB, "submit", "w2"), spec) < 2.0  # nor on its own name
        assert unanswered(w2, keys.orch_as(LAB, "cancel", "w2"), b"{}") < 2.0
    else:  # without rules, nothing stops a caller from naming itself as it likes: the rules bind names to callers
        own = WorkerDescriptor(worker_id="sim-of-alice", role="sim", robot="cartpole")
        assert alice.call(LEASE, LeaseRequest(worker=own, wait_s=0)).lease is None
    wild = f"{keys.root(LAB)}/orch/*"
    bad_keys = ((f"{keys.orch(LAB, 'lease')}/{'x' * 65}", "use 1-64 letters"),
                (f"{keys.orch(LAB, 'lease')}/w1/more", "one chunk after"),
                (f"{keys.orch(LAB, 'lease')}/*", "identity '\\*' is not allowed"))
    if with_acl:  # no rule allows a wildcard or a key beside one's own: no answer (deny by default)
        assert unanswered(w2, wild, spec) < 2.0
        for bad, _ in bad_keys:
            assert unanswered(w1, bad, ask) < 2.0
    else:  # the orchestrator answers exact keys only (a wildcard would slip past rules that match the keys they name)
        with pytest.raises(SpecError, match=r"orch/\* is not a key of endpoint [a-z-]+: query gplab/default/orch/"):
            query(w2.session, wild, spec, timeout=5.0)  # every endpoint refuses it, submit too
        for bad, why in bad_keys:
            with pytest.raises(SpecError, match=why):
                query(w1.session, bad, ask, timeout=5.0)
    assert alice.call(STATUS, StatusRequest()).experiments == []  # nothing was submitted; the daemon still serves
    assert call(w1.session, LAB, LEASE, LeaseRequest(worker=SIM, wait_s=0), identity="w1").lease is None
    # the first identity to lease under a worker id owns it: w2 cannot pose as w1's worker
    with pytest.raises(ForbiddenError, match="worker id 'sim-of-w1' is registered by identity 'w1', not 'w2': give "
                       "this worker another --id"):
        w2.call(LEASE, LeaseRequest(worker=SIM, wait_s=0))


@pytest.mark.integration
def test_a_user_cancels_only_the_experiments_it_submitted(lab: tuple[dict[str, Client], bool]) -> None:
    clients, with_acl = lab
    alice, bob = clients["alice"], clients["bob"]
    exp = alice.call(SUBMIT, SubmitRequest(spec=make_spec())).experiment_id
    (st,) = bob.call(STATUS, StatusRequest(experiment_id=exp)).experiments  # everyone in the lab reads it
    assert st.owner == "alice" and st.state == "running"
    cancel = CancelRequest(experiment_id=exp)
    if with_acl:  # alice's keys are not bob's to query, nor the anonymous one
        assert unanswered(bob, keys.orch_as(LAB, "cancel", "alice"), encode(cancel)) < 2.0
        assert unanswered(bob, keys.orch(LAB, "cancel"), encode(cancel)) < 2.0
    with pytest.raises(ForbiddenError, match=f"experiment {exp} was submitted by identity 'alice', not 'bob': only "
                       "its owner may cancel it; nothing changed"):
        bob.call(CANCEL, cancel)
    assert alice.call(STATUS, StatusRequest(experiment_id=exp)).experiments[0].state == "running"
    (st,) = alice.call(CANCEL, cancel).experiments
    assert st.state == "cancelled" and st.reason == "cancelled by alice"
    mine = bob.call(SUBMIT, SubmitRequest(spec=make_spec())).experiment_id  # bob's own: his to cancel
    assert bob.call(CANCEL, CancelRequest(experiment_id=mine)).experiments[0].owner == "bob"


@pytest.mark.integration
def test_a_job_s_kind_follows_the_certificate_s_role(lab: tuple[dict[str, Client], bool]) -> None:
    """A ``worker`` identity that says it is a learner gets no learn job (it would choose the trials of alice's
    experiment); a ``learner`` identity that says it is a sim worker gets no rollout; the learner still learns."""
    clients, with_acl = lab
    alice, w1, l1 = clients["alice"], clients["w1"], clients["l1"]
    exp = alice.call(SUBMIT, SubmitRequest(spec=make_spec(budget={"max_trials": 1}))).experiment_id
    posing = WorkerDescriptor(worker_id="learn-of-w1", role="learner")
    if not with_acl:  # without the rules no role is known: the descriptor decides, as it always did
        lease = w1.call(LEASE, LeaseRequest(worker=posing, wait_s=0)).lease
        assert lease is not None and lease.job.kind == "learn"
        return
    with pytest.raises(ForbiddenError, match="identity 'w1' holds a worker certificate: it leases as a sim worker "
                       r"only, not as a learner .* nothing was leased") as info:
        w1.call(LEASE, LeaseRequest(worker=posing, wait_s=0))
    assert info.value.code == "forbidden"
    as_sim = WorkerDescriptor(worker_id="sim-of-l1", role="sim", robot="cartpole")
    with pytest.raises(ForbiddenError, match="identity 'l1' holds a learner certificate: it leases as a learner "
                       "worker only, not as a sim"):
        l1.call(LEASE, LeaseRequest(worker=as_sim, wait_s=0))
    (st,) = alice.call(STATUS, StatusRequest(experiment_id=exp)).experiments
    assert st.state == "running" and st.iteration == 0
    assert {w.descriptor.worker_id for w in alice.call(WORKERS, WorkersRequest()).workers}.isdisjoint(
        {posing.worker_id, as_sim.worker_id})  # a refused lease registers nothing
    learn = l1.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease  # the learn job is still there, the learner's
    assert learn is not None and learn.job.kind == "learn" and learn.job.experiment_id == exp
    proposal = Proposal(iteration=0, trials=[TrialSpec(policy=RandomPolicySpec(), seed=0)])
    ack = l1.call(COMPLETE, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                       proposal=proposal))
    assert ack.accepted
    rollout = w1.call(LEASE, LeaseRequest(worker=SIM, wait_s=0)).lease  # and the worker rolls out, as ever
    assert rollout is not None and rollout.job.kind == "rollout"


def tokens(c: Client) -> set[str]:
    """The liveliness tokens the lab's router knows, as ``c`` sees them."""
    return {str(r.ok.key_expr) for r in c.session.liveliness().get(keys.alive_all(LAB), timeout=2.0)
            if r.ok is not None}


@pytest.mark.integration
def test_a_worker_s_presence_is_declared_under_its_own_identity_only(lab: tuple[dict[str, Client], bool]) -> None:
    clients, with_acl = lab
    alice, w1, w2 = clients["alice"], clients["w1"], clients["w2"]
    real = w1.declare_presence(SIM.worker_id)  # under alive/w1/
    forged = w2.session.liveliness().declare_token(keys.alive(LAB, SIM.worker_id, "w1"))  # w2 poses as w1
    mine = w2.declare_presence("sim-of-w2")
    by_alice = alice.session.liveliness().declare_token(keys.alive(LAB, "sim-of-alice", "alice"))
    try:
        deadline = time.monotonic() + 5
        want = {keys.alive(LAB, SIM.worker_id, "w1"), keys.alive(LAB, "sim-of-w2", "w2")}
        if not with_acl:  # wait for alice's token too: tokens arrive in no fixed order
            want.add(keys.alive(LAB, "sim-of-alice", "alice"))
        while not want <= (seen := tokens(clients["orchestrator"])) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert want <= seen
        # with the rules, alice's token never reaches the router; without them it does (names are not bound)
        assert (keys.alive(LAB, "sim-of-alice", "alice") in seen) is not with_acl
        real.undeclare()  # w1's own token goes: with the rules the key is gone; without, w2's forgery keeps it
        key = keys.alive(LAB, SIM.worker_id, "w1")
        deadline = time.monotonic() + (5 if with_acl else 1)
        while key in tokens(clients["orchestrator"]) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert (key in tokens(clients["orchestrator"])) is not with_acl
    finally:
        for t in (forged, mine, by_alice):
            t.undeclare()
