"""A job's kind follows the role of the identity that leases it (from the lab's access rules), not the worker's
descriptor (issue 25, item 2); an identity the rules do not name leases as its descriptor says."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from orchestrator.security.acl import acl_file_roles, identity_roles, lab_acl
from orchestrator.server.artifacts import ArtifactStore
from orchestrator.server.engine import Engine
from orchestrator.server.store import Store
from schemas.errors import ForbiddenError
from schemas.messages import LeaseRequest, WorkerDescriptor
from tests.helpers.engine import LEARN, SIM, Clock, propose, tx
from tests.helpers.specs import make_spec

ROLES = {"w1": "worker", "l1": "learner", "alice": "user", "room": "router", "orch": "orchestrator"}


def roled(tmp: Path) -> Engine:
    clock = Clock()
    return Engine(Store(tmp / "gplab.db"), ArtifactStore(tmp), lease_ttl_s=3.0, clock=clock, monotonic=clock,
                  roles=ROLES)


def test_the_roles_are_read_from_the_section_gplab_acl_writes(tmp_path: Path) -> None:
    acl = lab_acl("mylab", {"w1": "worker", "room": "router", "orch": "orchestrator"},
                  ["l1:learner", "alice:user", "w1", "nobody"])
    assert identity_roles(acl) == ROLES  # "nobody" has no role (no policy); this host's policy names no identity
    assert identity_roles(lab_acl("mylab", ["w1:worker"], trust_loopback=False)) == {"w1": "worker"}
    path = tmp_path / "acl.json"
    path.write_text(json.dumps(acl))
    assert acl_file_roles(path) == ROLES
    twice = {"policies": [{"id": "w1 (worker)"}, {"id": "w1 (learner)"}, {"id": "bad name (worker)"}]}
    with pytest.raises(ValueError, match="identity 'w1' has two roles, 'worker' and 'learner'"):
        identity_roles(twice)
    assert identity_roles({"policies": [{"id": "bad name (worker)"}, {"id": "x (pilot)"}, {"id": 3}, "y"]}) == {}
    with pytest.raises(ValueError, match="expected a list of policies"):
        identity_roles({"rules": []})
    path.write_text("[1]")
    with pytest.raises(ValueError, match=r"--acl .*acl.json: expected an access_control section"):
        acl_file_roles(path)
    with pytest.raises(ValueError, match=r"--acl .*gone.json: .*No such file"):
        acl_file_roles(tmp_path / "gone.json")


def test_a_worker_identity_gets_no_learn_job_and_a_learner_identity_no_rollout(tmp_path: Path) -> None:
    e = roled(tmp_path)
    exp = tx(e, e.submit, make_spec(budget={"max_trials": 2}))
    with pytest.raises(ForbiddenError, match="identity 'w1' holds a worker certificate: it leases as a sim worker "
                       "only, not as a learner \\(worker id 'learn-1'\\)") as info:
        tx(e, e.lease, LeaseRequest(worker=LEARN), "w1")
    assert info.value.code == "forbidden" and e.workers.refused_role == 1
    assert LEARN.worker_id not in e.workers.presence.descriptors and e.store.workers() == []  # nothing registered
    assert e.index.leases == {}  # the learn job is still queued
    for who in ("alice", "room"):
        with pytest.raises(ForbiddenError, match=f"identity '{who}' holds a (user|router) certificate: it takes no "
                           "jobs, not as a learner"):
            tx(e, e.lease, LeaseRequest(worker=LEARN), who)
    learn = tx(e, e.lease, LeaseRequest(worker=LEARN), "l1")
    assert learn is not None and learn.job.kind == "learn" and learn.job.experiment_id == exp
    with pytest.raises(ForbiddenError, match="identity 'l1' holds a learner certificate: it leases as a learner "
                       "worker only, not as a sim"):
        tx(e, e.lease, LeaseRequest(worker=WorkerDescriptor(worker_id="sim-9", role="sim", robot="cartpole")), "l1")
    assert e.workers.refused_role == 4


def test_unnamed_identities_and_the_orchestrator_lease_as_their_descriptor_says(tmp_path: Path) -> None:
    e = roled(tmp_path)
    for name in ("one", "two", "three"):
        tx(e, e.submit, make_spec(name=name, budget={"max_trials": 2}))
    propose(e, 1)  # in-process (identity None): as ever
    learn = tx(e, e.lease, LeaseRequest(worker=LEARN), "anonymous")  # not named by the rules (a loopback tool)
    assert learn is not None and learn.job.kind == "learn"
    other = WorkerDescriptor(worker_id="learn-2", role="learner")
    assert tx(e, e.lease, LeaseRequest(worker=other), "orch").job.kind == "learn"  # the lab's own: either kind
    rollout = tx(e, e.lease, LeaseRequest(worker=SIM), "w1")
    assert rollout is not None and rollout.job.kind == "rollout"
    assert e.workers.refused_role == 0
