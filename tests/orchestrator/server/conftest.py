"""Fixtures of the daemon tests: an orchestrator daemon in this process on real Zenoh and SQLite."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from orchestrator.client.bus import Client, wait_ready
from orchestrator.server.daemon import Orchestrator


@pytest.fixture
def daemon(tmp_path: Path, endpoint: str) -> Iterator[tuple[Orchestrator, Client]]:
    switch = sys.getswitchinterval()
    orch = Orchestrator(tmp_path / "data", listen=[endpoint], monitor=False).start()
    client = Client.connect(endpoint, timeout=10.0)
    try:
        wait_ready(client.session, client.lab)
        yield orch, client
    finally:
        client.close()
        orch.close()
        sys.setswitchinterval(switch)
