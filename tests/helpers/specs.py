"""The experiment spec most tests start from: a short cart-pole balance run of random search."""

from __future__ import annotations

from robots.cards import spec_from_data
from schemas.specs import ExperimentSpec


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
