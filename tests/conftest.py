"""Fixtures shared by every test: a free loopback endpoint. Shared functions live in :mod:`tests.helpers`."""

from __future__ import annotations

import pytest

from tests.helpers.ports import free_port


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"
