"""Model artifacts (GP-MPC's GP): stored with the proposal that carries them, checked against every reference."""

from __future__ import annotations

from pathlib import Path

import pytest

from schemas.errors import NotFoundError, SpecError
from schemas.gpmpc import GPMPCPolicySpec
from schemas.messages import LeaseRequest
from schemas.specs import TrialSpec
from tests.helpers.engine import BLOB, SIM, Clock, gpmpc_trial, learn, open_engine, tx
from tests.helpers.specs import make_spec


def test_a_proposal_stores_its_model_and_keeps_only_the_reference(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    exp = tx(e, e.submit, make_spec())
    assert tx(e, e.complete, learn(e, [gpmpc_trial(0)], BLOB)).accepted
    assert e.queries.model_data(exp, 0) == BLOB
    path = tmp_path / "experiments" / exp / "models" / "00000.safetensors"
    assert path.read_bytes() == BLOB and not list(path.parent.glob("*.tmp"))
    (stored,) = e.queries.proposals(exp)
    assert stored.model_b64 is None  # the database keeps the reference in the trial, not the bytes
    lease = tx(e, e.lease, LeaseRequest(worker=SIM))
    assert isinstance(lease.job.trial.policy, GPMPCPolicySpec) and lease.job.trial.policy.model.size == len(BLOB)
    with pytest.raises(NotFoundError, match="iteration 3"):
        e.queries.model_data(exp, 3)


@pytest.mark.parametrize(("trials", "model", "match"), [
    ([gpmpc_trial(0)], None, "does not carry"),                           # a reference without the bytes
    ([gpmpc_trial(0, data=b"other")], BLOB, "does not carry"),            # digest of different bytes
    ([gpmpc_trial(5)], BLOB, "in the future"),
])
def test_a_reference_that_does_not_match_is_refused_and_nothing_is_stored(
        tmp_path: Path, trials: list[TrialSpec], model: bytes | None, match: str) -> None:
    e = open_engine(tmp_path, Clock())
    exp = tx(e, e.submit, make_spec())
    c = learn(e, trials, model)
    with pytest.raises(SpecError, match=match):
        tx(e, e.complete, c)
    assert not (tmp_path / "experiments" / exp / "models").exists() or not any(
        (tmp_path / "experiments" / exp / "models").iterdir())
    assert e.queries.proposals(exp) == [] and e.queries.trial_records(exp) == []


def test_bad_base64_is_refused(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    tx(e, e.submit, make_spec())
    c = learn(e, [], None)
    assert c.proposal is not None
    bad = c.model_copy(update={"proposal": c.proposal.model_copy(update={"model_b64": "%%% not base64"})})
    with pytest.raises(SpecError, match="not valid base64"):
        tx(e, e.complete, bad)
