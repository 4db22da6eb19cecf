"""Robot variants and named models in the engine, on a real SQLite file (no bus).

A proposal whose trials name a variant the spec lacks is refused and nothing is stored; a rollout job
carries its variant's merged robot. A ``save_as`` name is taken at submit and moves to each model
artifact its experiment's proposals carry (in the proposal's commit); a ``meta`` experiment is pinned
at submit and its learn jobs carry the pin; unknown or taken names are refused.
"""

from __future__ import annotations

import base64
import hashlib
from pathlib import Path

import pytest

from orchestrator.server.check import check
from orchestrator.server.engine import Engine
from schemas.errors import ConflictError, NotFoundError, SpecError
from schemas.messages import Completion, LeaseRequest, NamedModelRef, Proposal
from schemas.specs import RandomPolicySpec, TrialSpec
from tests.helpers.engine import LEARN, SIM, Clock, gpmpc_trial, learn, open_engine, result, tx
from tests.helpers.specs import make_spec

VARIANTS = [{"pole_mass": 0.4, "pole_length": 0.6}, {"pole_mass": 0.8}]
BLOB0 = b"meta-model-0" * 50
BLOB1 = b"meta-model-1" * 70


def trials(*variants: int | None) -> list[TrialSpec]:
    return [TrialSpec(policy=RandomPolicySpec(), seed=k, variant=v) for k, v in enumerate(variants)]


def finish_rollouts(e: Engine) -> None:
    while (lease := tx(e, e.lease, LeaseRequest(worker=SIM))) is not None:
        tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done",
                                     result=result()))


def ref_of(name: str, exp: str, iteration: int, data: bytes) -> NamedModelRef:
    return NamedModelRef(name=name, experiment_id=exp, iteration=iteration, sha256=hashlib.sha256(data).hexdigest(),
                         size=len(data))


# ------------------------------------------------------------------------------------------- variants


@pytest.mark.parametrize(("spec_variants", "bad", "match"), [
    (VARIANTS, 2, r"proposal.trials\[1\].variant: variant 2 is out of range: the experiment has 2 robot variant"),
    (None, 0, r"proposal.trials\[1\].variant: variant 0: the experiment has no robot_variants"),
])
def test_a_proposal_naming_a_variant_the_spec_lacks_is_refused_and_the_engine_keeps_serving(
        tmp_path: Path, spec_variants: list[dict[str, float]] | None, bad: int, match: str) -> None:
    e = open_engine(tmp_path, Clock())
    exp = tx(e, e.submit, make_spec(robot_variants=spec_variants))
    lease = tx(e, e.lease, LeaseRequest(worker=LEARN))
    refused = Completion(lease_id=lease.lease_id, worker_id=LEARN.worker_id, outcome="done",
                         proposal=Proposal(iteration=0, trials=trials(None, bad)))
    with pytest.raises(SpecError, match=match):
        tx(e, e.complete, refused)
    assert e.store.trial_count(exp) == 0 and e.queries.proposals(exp) == []  # nothing of it was kept
    assert tx(e, e.lease, LeaseRequest(worker=SIM)) is None
    good = refused.model_copy(update={"proposal": Proposal(iteration=0, trials=trials(None, None))})
    assert tx(e, e.complete, good).accepted  # the same lease still completes with a good proposal
    assert e.store.trial_count(exp) == 2


def test_the_rollout_job_carries_the_merged_robot_and_the_records_say_what_the_variant_overrides(
        tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    spec = make_spec(robot={"name": "cartpole", "cart_mass": 0.7}, robot_variants=VARIANTS)
    exp = tx(e, e.submit, spec)
    lease = tx(e, e.lease, LeaseRequest(worker=LEARN))
    tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                 proposal=Proposal(iteration=0, trials=trials(1, None, 0))))
    robots = {}
    for _ in range(3):
        job = tx(e, e.lease, LeaseRequest(worker=SIM)).job
        assert job.kind == "rollout"
        robots[job.trial_index] = job.robot
        assert job.trial.variant == [1, None, 0][job.trial_index]
    assert robots[0] == spec.robot_for(1) and robots[0].pole_mass == 0.8 and robots[0].cart_mass == 0.7
    assert robots[1] == spec.robot
    assert (robots[2].pole_mass, robots[2].pole_length) == (0.4, 0.6)
    records = e.queries.trial_records(exp)
    assert [t.spec.variant for t in records] == [1, None, 0]
    assert [t.variant_overrides for t in records] == [{"pole_mass": 0.8}, None, VARIANTS[0]]


def test_an_experiment_without_variants_lists_no_overrides(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    exp = tx(e, e.submit, make_spec())
    lease = tx(e, e.lease, LeaseRequest(worker=LEARN))
    tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                 proposal=Proposal(iteration=0, trials=trials(None))))
    assert [(t.spec.variant, t.variant_overrides) for t in e.queries.trial_records(exp)] == [(None, None)]
    assert tx(e, e.lease, LeaseRequest(worker=SIM)).job.robot == make_spec().robot


# -------------------------------------------------------------------------------------------- named models


def test_a_save_as_name_is_held_at_submit_and_moves_to_each_newest_artifact(tmp_path: Path) -> None:
    clock = Clock()
    e = open_engine(tmp_path, clock)
    exp = tx(e, e.submit, make_spec(name="meta", robot_variants=VARIANTS, model={"save_as": "cp-meta"},
                                    budget={"max_trials": 6}))
    (held,) = e.models.listing()
    assert (held.name, held.experiment_id, held.iteration, held.size, held.robot, held.algorithm) == (
        "cp-meta", exp, None, None, "cartpole", "random")
    assert held.ref() is None
    clock.t += 5
    assert tx(e, e.complete, learn(e, [gpmpc_trial(0, BLOB0)], BLOB0)).accepted
    (named,) = e.models.listing("cp-meta")
    assert named.ref() == ref_of("cp-meta", exp, 0, BLOB0) and named.updated_at == clock.t
    assert named.created_at == held.created_at
    finish_rollouts(e)
    bad = learn(e, [gpmpc_trial(1, b"not these bytes")], BLOB1)
    with pytest.raises(SpecError):  # refused in its savepoint: the name does not move
        tx(e, e.complete, bad)
    assert e.models.listing()[0].ref() == ref_of("cp-meta", exp, 0, BLOB0)
    clock.t += 5
    assert tx(e, e.complete, bad.model_copy(update={"proposal": bad.proposal.model_copy(  # type: ignore[union-attr]
        update={"trials": [gpmpc_trial(1, BLOB1)]})})).accepted
    assert e.models.listing()[0].ref() == ref_of("cp-meta", exp, 1, BLOB1)  # the newest artifact
    finish_rollouts(e)
    assert tx(e, e.complete, learn(e, [gpmpc_trial(1, BLOB1)], None)).accepted  # no new artifact: it stays
    assert e.models.listing()[0].ref() == ref_of("cp-meta", exp, 1, BLOB1)
    with pytest.raises(NotFoundError, match="no model named 'nope'; known: cp-meta"):
        e.models.listing("nope")


def test_a_second_experiment_claiming_the_name_is_refused_with_its_holder(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    first = tx(e, e.submit, make_spec(name="a", model={"save_as": "cp-meta"}))
    with pytest.raises(ConflictError, match=f"the name 'cp-meta' is held by experiment {first} "
                                            r"\(running; no model yet\); choose another name"):
        tx(e, e.submit, make_spec(name="b", model={"save_as": "cp-meta"}))
    assert len(e.status()) == 1 and len(e.index.specs) == 1  # nothing of the refused one was stored
    tx(e, e.complete, learn(e, [], BLOB0))
    assert e.status(first)[0].state == "done"  # no trials proposed: the experiment ends, the name keeps its model
    with pytest.raises(ConflictError, match=rf"held by experiment {first} \(done; it points at its model of "
                                            "iteration 0"):
        tx(e, e.submit, make_spec(name="b", model={"save_as": "cp-meta"}))
    assert e.models.listing()[0].experiment_id == first


def test_a_name_whose_holder_ended_without_a_model_is_free_again(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    first = tx(e, e.submit, make_spec(name="a", model={"save_as": "cp-meta"}))
    tx(e, e.cancel, first)
    second = tx(e, e.submit, make_spec(name="b", model={"save_as": "cp-meta"}))
    assert [(m.name, m.experiment_id) for m in e.models.listing()] == [("cp-meta", second)]


def test_meta_is_pinned_at_submit_and_every_learn_job_carries_the_pin(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    with pytest.raises(NotFoundError, match=r"model\.meta: no model named 'cp-meta'; known: none"):
        tx(e, e.submit, make_spec(model={"meta": "cp-meta"}))
    source = tx(e, e.submit, make_spec(name="meta", model={"save_as": "cp-meta"}, budget={"max_trials": 6}))
    with pytest.raises(NotFoundError, match=f"model 'cp-meta' has no artifact yet \\(experiment {source} holds"):
        tx(e, e.submit, make_spec(model={"meta": "cp-meta"}))
    tx(e, e.complete, learn(e, [gpmpc_trial(0, BLOB0)], BLOB0))
    with pytest.raises(NotFoundError, match="no model named 'cp-mta'; known: cp-meta"):
        tx(e, e.submit, make_spec(model={"meta": "cp-mta"}))
    with pytest.raises(SpecError, match="model 'cp-meta' was learned on cartpole; this experiment runs arm"):
        tx(e, e.submit, make_spec(robot={"name": "arm"}, task={"name": "reach"},
                                  algorithm={"kind": "random", "bounds": [[-1, 1]] * 8}, model={"meta": "cp-meta"}))
    finish_rollouts(e)
    newer = learn(e, [gpmpc_trial(1, BLOB1)], BLOB1)  # the source's next learn job, leased
    user = tx(e, e.submit, make_spec(name="unseen", model={"meta": "cp-meta", "save_as": "cp-unseen"}))
    pinned = ref_of("cp-meta", source, 0, BLOB0)
    assert e.models.pin(user) == pinned and e.models.pin(source) is None
    tx(e, e.complete, newer)  # the source ships a newer model ...
    assert e.models.listing("cp-meta")[0].ref() == ref_of("cp-meta", source, 1, BLOB1)
    lease = tx(e, e.lease, LeaseRequest(worker=LEARN))
    assert lease.job.kind == "learn" and lease.job.experiment_id == user
    assert lease.job.base_model == pinned  # ... the experiment pinned before it keeps its pin
    assert e.queries.model_data(source, pinned.iteration) == BLOB0  # what the learner fetches by the pin
    tx(e, e.cancel, user)
    assert e.models.pin(user) == pinned  # the pin is the experiment's record, kept after it ends


def test_check_verifies_named_models_and_pins(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    source = tx(e, e.submit, make_spec(name="meta", model={"save_as": "cp-meta"}))
    tx(e, e.complete, learn(e, [gpmpc_trial(0, BLOB0)], BLOB0))
    tx(e, e.submit, make_spec(name="unseen", model={"meta": "cp-meta"}))
    e.store.close()
    rep = check(tmp_path, sweep=False)
    assert rep.ok and rep.models_checked == 2, rep.lines()
    e.artifacts.model_path(source, 0).write_bytes(b"x" * len(BLOB0))
    problems = check(tmp_path, sweep=False).problems
    assert any("named model 'cp-meta'" in p and "sha256" in p for p in problems), problems
    assert any("model 'cp-meta' that unseen-" in p for p in problems), problems


def test_models_survive_a_restart(tmp_path: Path) -> None:
    clock = Clock()
    e = open_engine(tmp_path, clock)
    source = tx(e, e.submit, make_spec(name="meta", model={"save_as": "cp-meta"}))
    tx(e, e.complete, learn(e, [gpmpc_trial(0, BLOB0)], BLOB0))
    user = tx(e, e.submit, make_spec(name="unseen", model={"meta": "cp-meta"}))
    e.store.close()
    again = open_engine(tmp_path, clock)
    assert again.models.listing()[0].ref() == ref_of("cp-meta", source, 0, BLOB0)
    lease = tx(again, again.lease, LeaseRequest(worker=LEARN))
    assert lease.job.experiment_id == user and lease.job.base_model == ref_of("cp-meta", source, 0, BLOB0)
    assert base64.b64encode(again.queries.model_data(source, 0)) == base64.b64encode(BLOB0)
