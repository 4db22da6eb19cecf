"""Shared fixtures: specs, free loopback ports, and process helpers for integration tests."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from robots.cards import spec_from_data
from schemas.specs import ExperimentSpec

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def make_spec(**over: object) -> ExperimentSpec:
    data: dict[str, object] = {
        "name": "t",
        "robot": {"name": "cartpole"},
        "task": {"name": "balance", "duration_s": 1.0},
        "algorithm": {"kind": "random", "bounds": [[-1, 1]] * 4, "batch_size": 2},
        "budget": {"max_trials": 4},
    }
    data.update(over)
    return spec_from_data(data)
