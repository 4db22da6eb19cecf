"""A real orchestrator process on loopback: malformed specs and bytes are refused, the daemon keeps serving."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from orchestrator.client.bus import call, open_client, query
from orchestrator.client.sdk import Lab
from schemas import keys
from schemas.endpoints import STATUS
from schemas.errors import GplabError, NotFoundError, SpecError
from schemas.messages import StatusReply, StatusRequest
from tests.helpers.procs import ProcGroup, wait_ready

pytestmark = pytest.mark.integration


@pytest.fixture
def orch(tmp_path: Path, endpoint: str) -> Iterator[str]:
    g = ProcGroup(tmp_path / "logs")
    g.orchestrator(endpoint, tmp_path / "data")
    try:
        wait_ready(endpoint)
        yield endpoint
    finally:
        g.close()


GARBAGE = [b"", b"\x00\xff\xfe not json", b"[1, 2, 3]", b'{"unexpected": true}', b'{"worker": 5}',
           b"{" * 10000]


def test_malformed_bytes_to_every_endpoint(orch: str) -> None:
    s = open_client(orch)
    try:
        for ep in keys.ORCH_ENDPOINTS:
            for junk in GARBAGE:
                if ep in ("status", "workers", "models") and junk == b"":
                    continue  # an empty status/workers/models request asks for everything
                with pytest.raises(GplabError) as info:
                    query(s, keys.orch(keys.DEFAULT_LAB, ep), junk, timeout=5.0)
                msg = str(info.value)
                assert msg and "internal" not in msg.lower(), (ep, junk[:20], msg)
        # still serving
        reply = call(s, keys.DEFAULT_LAB, STATUS, StatusRequest(), timeout=5.0)
        assert isinstance(reply, StatusReply)
    finally:
        s.close()


def test_malformed_spec_is_refused_with_field_names(orch: str) -> None:
    with Lab.connect(orch) as lab:
        s = lab.session
        bad = b'{"name": "x", "robot": {"name": "cartpole", "pole_length": -2}, "task": {"name": "balance"},' \
              b' "algorithm": {"kind": "bo", "bounds": [[0, 1]]}}'
        with pytest.raises(SpecError) as info:
            query(s, keys.orch(keys.DEFAULT_LAB, "submit"), bad, timeout=5.0)
        msg = str(info.value)
        assert "robot.cartpole.pole_length" in msg and "greater than" in msg
        with pytest.raises(NotFoundError):
            lab.experiment("nope-0001-abc").status()
        assert lab.experiments() == []  # nothing was stored
