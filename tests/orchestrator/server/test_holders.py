"""A lease's keys name its caller: the identity parsed from a key, and the record of who took each lease."""

from __future__ import annotations

from types import SimpleNamespace
from typing import cast

import pytest

from orchestrator.server.holders import SLACK, LeaseHolders
from schemas import keys
from schemas.errors import StaleLeaseError
from schemas.messages import Lease


def test_the_key_of_a_lease_endpoint_names_its_caller() -> None:
    assert keys.orch_as("lab1", "lease", "w1") == "gplab/lab1/orch/lease/w1"
    assert keys.orch_as("lab1", "complete") == "gplab/lab1/orch/complete/anonymous"
    assert keys.orch_as("lab1", "status", "w1") == "gplab/lab1/orch/status"  # other endpoints: their exact key
    assert keys.orch_served("lab1", "renew") == "gplab/lab1/orch/renew/**"
    assert keys.orch_served("lab1", "submit") == "gplab/lab1/orch/submit"
    assert keys.caller("lab1", "lease", "gplab/lab1/orch/lease/w1") == "w1"
    assert keys.caller("lab1", "lease", "gplab/lab1/orch/lease") == keys.ANONYMOUS  # the bare key
    assert keys.caller("lab1", "submit", "gplab/lab1/orch/submit") == ""
    with pytest.raises(ValueError, match="not allowed"):
        keys.orch_as("lab1", "lease", "w 1")


@pytest.mark.parametrize(("endpoint", "key", "why"), [
    ("lease", "gplab/lab1/orch/lease/" + "x" * 65, "identity 'x+' is not allowed: use 1-64"),
    ("lease", "gplab/lab1/orch/lease/bad@name", "identity 'bad@name' is not allowed"),
    ("lease", "gplab/lab1/orch/lease/*", r"identity '\*' is not allowed"),
    ("renew", "gplab/lab1/orch/renew/w1/extra", "one chunk after gplab/lab1/orch/renew/"),
    ("complete", "gplab/lab1/orch/**", "is not a key of endpoint complete: query gplab/lab1/orch/complete/<identity>"),
    ("submit", "gplab/lab1/orch/*", "wildcards are refused"),
    ("status", "gplab/lab1/orch/sta$*", "query gplab/lab1/orch/status itself"),
])
def test_a_wildcard_or_a_malformed_identity_is_refused_with_the_reason(endpoint: str, key: str, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        keys.caller("lab1", endpoint, key)


def lease(lease_id: str) -> Lease:
    return cast(Lease, SimpleNamespace(lease_id=lease_id))  # only its id matters here


def test_a_lease_is_renewed_and_completed_by_the_identity_that_took_it_only() -> None:
    h = LeaseHolders("lab1")
    assert h.took(None, "w1") is None
    assert h.took(lease("L1"), "w1") is not None and h.holder("L1") == "w1"
    h.check("L1", "w1", "renewal")
    with pytest.raises(StaleLeaseError, match="lease L1 was taken by identity 'w1', not 'w2': its completion is "
                       "refused and nothing changed"):
        h.check("L1", "w2", "completion")
    h.claim("L1", "w2")  # a claim never moves a recorded lease
    assert h.holder("L1") == "w1" and h.refused == 1


def test_a_lease_from_before_a_restart_is_bound_by_its_first_accepted_renewal() -> None:
    h = LeaseHolders("lab1")  # a fresh orchestrator: nothing recorded
    h.check("L0", "w2", "renewal")  # passes: the engine decides (worker id, lease state)
    h.claim("L0", "w1")  # the engine accepted w1's renewal
    with pytest.raises(StaleLeaseError, match="taken by identity 'w1', not 'w2'"):
        h.check("L0", "w2", "completion")


def test_records_of_ended_leases_are_dropped_once_they_outnumber_the_live_ones() -> None:
    h = LeaseHolders("lab1")
    for k in range(SLACK + 3):
        h.took(lease(f"L{k}"), "w1")
    h.prune({"L0": object()})
    assert h.holder("L0") == "w1" and h.holder("L1") is None
    h.took(lease("L1"), "w1")
    h.prune({})  # under the slack: kept
    assert h.holder("L1") == "w1"
