"""The chaos soak's workload (:mod:`chaos`): the three experiments of its first phase, the strict experiment of its
second (one attempt per trial), and the requests of one oversize burst.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from robots.cards import spec_from_data  # noqa: E402
from schemas.endpoints import COMPLETE, SUBMIT  # noqa: E402
from schemas.messages import MAX_MESSAGE_BYTES  # noqa: E402

#: The size of the large malformed requests of an oversize burst (under the message bound).
BIG_BYTES = 18 * 1024 * 1024


def specs(trials: int, seed: int) -> list[Any]:
    """The first phase's three experiments (random search on the cart-pole, 20 attempts per trial allowed),
    ``trials`` trials in all."""
    out = []
    for k, n in enumerate((trials - 2 * (trials // 3), trials // 3, trials // 3)):
        out.append(spec_from_data({
            "name": f"chaos-{k}", "robot": {"name": "cartpole"}, "task": {"name": "balance", "duration_s": 1.0},
            "algorithm": {"kind": "random", "bounds": [[-20, 20]] * 4, "batch_size": 4},
            "budget": {"max_trials": n}, "seed": seed + k, "max_attempts": 20}))
    return out


def strict_spec(trials: int, seed: int) -> Any:
    """The strict phase's experiment: one attempt per trial, so a lost finished result shows as a failed trial."""
    return spec_from_data({
        "name": "chaos-strict", "robot": {"name": "cartpole"}, "task": {"name": "balance", "duration_s": 1.0},
        "algorithm": {"kind": "random", "bounds": [[-20, 20]] * 4, "batch_size": 4},
        "budget": {"max_trials": trials}, "seed": seed + 100, "max_attempts": 1})


def oversize_payloads() -> list[tuple[str, str, bytes]]:
    """(label, endpoint, payload) of one oversize burst: one just over the message bound, two large malformed
    ones under it (a submit whose spec is one long string, a completion of a forged lease)."""
    pad = b"x" * BIG_BYTES
    return [("submit over the bound", SUBMIT.name, b'{"spec": "' + b"x" * (MAX_MESSAGE_BYTES + 1) + b'"}'),
            ("submit 18 MB malformed", SUBMIT.name, b'{"spec": "' + pad + b'"}'),
            ("completion 18 MB forged", COMPLETE.name,
             b'{"lease_id": "forged", "worker_id": "chaos-forger", "mcap_b64": "' + pad + b'"}')]
