"""The client bus on real Zenoh sessions in this process: configs, typed calls, refusals, no answer."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from orchestrator.client.bus import Client, call, client_config, open_client, query, router_config, wait_ready
from schemas import keys
from schemas.endpoints import STATUS, SUBMIT, TRIAL_DATA, encode
from schemas.errors import GplabError, NotFoundError, SpecError, StaleLeaseError, UnavailableError
from schemas.messages import ErrorReply, StatusReply, StatusRequest, SubmitReply, SubmitRequest, TrialDataRequest
from tests.helpers.ports import free_port
from tests.helpers.specs import make_spec
from tests.helpers.stub import Stub


@pytest.fixture
def stub(endpoint: str) -> Iterator[tuple[Stub, Client]]:
    s = Stub(endpoint)
    c = Client.connect(endpoint, timeout=3.0)
    try:
        yield s, c
    finally:
        c.close()
        s.close()


def test_router_and_client_configs() -> None:
    r = router_config(["tcp/127.0.0.1:7777"])
    assert json.loads(r.get_json("mode")) == "router"
    assert json.loads(r.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7777"]
    assert json.loads(r.get_json("scouting/multicast/enabled")) is False
    c = client_config(["tcp/10.0.0.1:7447"])
    assert json.loads(c.get_json("mode")) == "client" and json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    w = client_config(["tcp/10.0.0.1:7447"], wait_forever=True)
    assert json.loads(w.get_json("connect/timeout_ms")) == -1  # workers wait for the router forever


def test_no_orchestrator_is_unavailable_with_a_hint() -> None:
    port = free_port()
    t0 = time.monotonic()
    with pytest.raises(UnavailableError, match="Is `gplab orchestrator`"):
        open_client(f"tcp/127.0.0.1:{port}")
    assert time.monotonic() - t0 < 10


def test_typed_call_round_trip(stub: tuple[Stub, Client]) -> None:
    s, c = stub
    s.answers["submit"] = lambda data: (encode(SubmitReply(experiment_id="t-0001-abc")), None)
    spec = SubmitRequest(spec=make_spec(), request_id="submit-1")
    reply = c.call(SUBMIT, spec)
    assert reply == SubmitReply(experiment_id="t-0001-abc")
    name, sent = s.seen[-1]
    assert name == "submit" and SUBMIT.decode_request(sent) == spec  # what went out is the spec, encoded once
    s.answers["trial-data"] = lambda data: (b"\x89MCAP\x00raw", None)
    assert call(c.session, c.lab, TRIAL_DATA, TrialDataRequest(experiment_id="e", index=0)) == b"\x89MCAP\x00raw"


@pytest.mark.parametrize(("code", "cls"), [("invalid", SpecError), ("not_found", NotFoundError),
                                           ("stale_lease", StaleLeaseError), ("something-new", GplabError)])
def test_refusals_come_back_as_the_matching_error(stub: tuple[Stub, Client], code: str, cls: type) -> None:
    s, c = stub
    s.answers["status"] = lambda data: (None, encode(ErrorReply(code=code, message=f"refused: {code}")))
    with pytest.raises(cls, match=f"refused: {code}") as info:
        c.call(STATUS, StatusRequest())
    assert type(info.value) is cls


def test_an_error_reply_that_is_not_ours_keeps_its_text(stub: tuple[Stub, Client]) -> None:
    s, c = stub
    s.answers["status"] = lambda data: (None, b"plain text from something else")
    with pytest.raises(GplabError, match="plain text from something else"):
        query(c.session, keys.orch(c.lab, "status"), b"{}", timeout=3.0)


def test_a_reply_of_the_wrong_type_is_a_spec_error(stub: tuple[Stub, Client]) -> None:
    s, c = stub
    s.answers["status"] = lambda data: (b'{"experiment_id": "x"}', None)  # a SubmitReply, not a StatusReply
    with pytest.raises(SpecError, match="StatusReply"):
        c.call(STATUS, StatusRequest())


def test_no_reply_and_a_hung_orchestrator_are_unavailable(stub: tuple[Stub, Client]) -> None:
    s, c = stub
    with pytest.raises(UnavailableError, match="no answer on gplab/default/orch/status"):
        c.call(STATUS, StatusRequest())  # the query ended without a reply
    s.hold.add("status")
    t0 = time.monotonic()
    with pytest.raises(UnavailableError):
        c.call(STATUS, StatusRequest(), timeout=0.5)
    assert 0.4 < time.monotonic() - t0 < 5  # a hung queryable costs the timeout, not more
    with pytest.raises(UnavailableError):
        wait_ready(c.session, c.lab, timeout=0.5)


def test_wait_ready_returns_once_status_answers(stub: tuple[Stub, Client]) -> None:
    s, c = stub
    answered: list[float] = []

    def late(data: bytes) -> tuple[bytes | None, bytes | None]:
        answered.append(time.monotonic())
        return encode(StatusReply(experiments=[])), None

    s.answers["status"] = late
    wait_ready(c.session, c.lab, timeout=5.0)
    assert answered


def test_presence_token_is_seen_by_a_liveliness_subscriber(stub: tuple[Stub, Client]) -> None:
    s, c = stub
    seen: list[Any] = []
    sub = s.session.liveliness().declare_subscriber(keys.alive_all(c.lab), lambda sample: seen.append(
        (str(sample.key_expr), sample.kind)), history=True)
    try:
        token = c.declare_presence("worker-7")
        deadline = time.monotonic() + 5
        while not seen and time.monotonic() < deadline:
            time.sleep(0.02)
        token.undeclare()
        while len(seen) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        sub.undeclare()
    assert seen[0] == ("gplab/default/alive/anonymous/worker-7", zenoh.SampleKind.PUT)
    assert seen[1] == ("gplab/default/alive/anonymous/worker-7", zenoh.SampleKind.DELETE)


def test_a_waiting_client_is_back_within_a_second_of_its_router_s_return(endpoint: str) -> None:
    """A worker's session (``wait_forever``) tries its router again every second at most: after the router was
    away for 3.5 s (a restarted orchestrator), a call answers within about a second of its return. With Zenoh's
    default (1 s doubling up to 4 s: tries at 1, 3 and 7 s) it came back 3.5 s after the router did."""
    s = Stub(endpoint)
    s.answers["status"] = lambda _: (encode(StatusReply(experiments=[])), None)
    w = Client(open_client(endpoint, wait_forever=True), timeout=1.0)
    try:
        wait_ready(w.session, w.lab)
        s.close()
        time.sleep(3.5)
        s = Stub(endpoint)
        s.answers["status"] = lambda _: (encode(StatusReply(experiments=[])), None)
        back = time.monotonic()
        wait_ready(w.session, w.lab, timeout=15.0)
        assert time.monotonic() - back < 2.0
    finally:
        w.close()
        s.close()
