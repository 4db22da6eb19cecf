"""The typed endpoint table: one entry per orchestrator key, requests decoded with readable refusals."""

from __future__ import annotations

import pytest

from schemas import keys
from schemas.endpoints import ENDPOINTS, STATUS, SUBMIT, TRIAL_DATA, decode_json, encode, parse
from schemas.errors import SpecError, TooLargeError
from schemas.messages import MAX_MESSAGE_BYTES, StatusReply, StatusRequest, SubmitRequest
from tests.helpers.specs import make_spec


def test_table_names_every_key_of_the_key_space() -> None:
    assert tuple(ENDPOINTS) == keys.ORCH_ENDPOINTS
    for name, ep in ENDPOINTS.items():
        assert ep.name == name and ep.doc
        assert keys.orch("lab1", name) == f"gplab/lab1/orch/{name}"


def test_requests_and_replies_round_trip() -> None:
    spec = make_spec()
    assert SUBMIT.decode_request(encode(spec)) == SubmitRequest(spec=spec)  # a bare spec: clients before ids
    req = SubmitRequest(spec=spec, request_id="submit-abc")
    assert SUBMIT.decode_request(encode(req)) == req
    assert STATUS.decode_request(b"") == StatusRequest()  # empty payload: every field at its default
    reply = StatusReply(experiments=[])
    assert STATUS.decode_reply(encode(reply)) == reply
    assert TRIAL_DATA.decode_reply(b"\x89MCAP raw") == b"\x89MCAP raw"  # raw bytes pass through


def test_refusals_name_the_field() -> None:
    with pytest.raises(SpecError, match=r"task\.name"):
        SUBMIT.decode_request(b'{"name": "x", "robot": {"name": "cartpole"}, "task": {"name": "fly!"},'
                              b' "algorithm": {"kind": "random", "bounds": [[0, 1]]}}')
    with pytest.raises(SpecError, match="experiment_id"):
        parse(StatusRequest, b'{"experiment_id": 5}')
    with pytest.raises(SpecError, match="not valid JSON"):
        decode_json(b"{" * 100_000)  # nesting beyond the parser's recursion limit is a refusal, not a crash
    with pytest.raises(TooLargeError):
        STATUS.decode_request(b" " * (MAX_MESSAGE_BYTES + 1))
