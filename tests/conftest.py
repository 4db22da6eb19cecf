"""Fixtures shared by every test: a free loopback endpoint, a group of started processes. Shared functions live in
:mod:`tests.helpers`."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.helpers.ports import free_port
from tests.helpers.procs import ProcGroup


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def group(tmp_path: Path) -> Iterator[ProcGroup]:
    """Processes a test starts (real orchestrators, workers, learners, routers), logged under ``tmp_path/logs`` and
    stopped when the test ends."""
    g = ProcGroup(tmp_path / "logs")
    yield g
    g.close()
