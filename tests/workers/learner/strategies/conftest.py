"""Fixtures of the strategy tests: one torch thread, and the toy loop of :mod:`tests.helpers.toy_loop`."""

from __future__ import annotations

import pytest
import torch

from tests.helpers.toy_loop import Toy


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Run the numerics on one thread: the matrices are tiny, and spinning OpenMP workers on a busy
    machine cost more than they gain."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def toy() -> type[Toy]:
    """Spec/job builders and the in-memory trial loop."""
    return Toy
