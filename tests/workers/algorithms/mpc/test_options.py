"""GP-MPC's planner options: checked when made, the same object handed from the controller to every solve."""

from __future__ import annotations

from dataclasses import FrozenInstanceError, replace
from typing import Any

import pytest
import torch

import workers.algorithms.mpc.controller as controller_module
from workers.algorithms.mpc import (
    CONTROLLER_OPTIONS,
    DEFAULT_OPTIONS,
    LinearConstraint,
    MPCController,
    MPCOptions,
    chance_z,
)

DT = torch.float64


class Still:
    """``x' = x + u`` in one dimension: the GP-free dynamics of the controller test."""

    def moments(self, m: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return m[1:2], torch.zeros(1, 1, dtype=DT), torch.tensor([[0.0], [1.0]], dtype=DT)


class Upward:
    def expected(self, m: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return -m[0]


def test_the_defaults_are_the_former_keyword_defaults() -> None:
    former = MPCOptions(mode="chance", delta=0.05, max_iters=100, tol=1e-6, feas_tol=1e-6, phase1_iters=None,
                        active_band=None, jacobian="auto", objective_scale=1.0, backend="auto", solver="slsqp",
                        curvature="auto")
    assert former == DEFAULT_OPTIONS
    assert replace(DEFAULT_OPTIONS, max_iters=30, solver="sqp") == CONTROLLER_OPTIONS
    with pytest.raises(FrozenInstanceError):
        DEFAULT_OPTIONS.mode = "mean"  # type: ignore[misc]


@pytest.mark.parametrize(("kw", "match"), [
    ({"mode": "soft"}, "mode must be one of"), ({"backend": "jax"}, "backend must be one of"),
    ({"solver": "ipopt"}, "solver must be one of"), ({"jacobian": "forward"}, "jacobian must be one of"),
    ({"curvature": "exact"}, "curvature must be one of"), ({"max_iters": 0}, "max_iters must be >= 1"),
    ({"objective_scale": 0.0}, "objective_scale must be positive"), ({"delta": 0.7}, "delta must lie in"),
])
def test_a_bad_option_is_refused_when_made(kw: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MPCOptions(**kw)
    with pytest.raises(ValueError, match=match):
        replace(DEFAULT_OPTIONS, **kw)


def test_the_back_off_follows_the_mode() -> None:
    assert MPCOptions(delta=0.1).z == chance_z(0.1)
    assert MPCOptions(mode="mean", delta=0.7).z == 0.0 and MPCOptions(mode="none").z == 0.0
    assert MPCOptions(max_iters=7).phase1_cap == 7 and MPCOptions(max_iters=7, phase1_iters=2).phase1_cap == 2


def test_the_controller_hands_its_options_intact_to_every_solve(monkeypatch: pytest.MonkeyPatch) -> None:
    options = MPCOptions(mode="mean", delta=0.3, max_iters=4, solver="sqp", backend="torch")
    ctl = MPCController(Still(), (), Upward(), 3, torch.tensor([-1.0]), torch.tensor([1.0]),
                        LinearConstraint(torch.tensor([[1.0]]), torch.tensor([0.5])), options)
    seen: list[MPCOptions] = []
    real = controller_module.solve_mpc

    def spy(*args: Any, **kw: Any) -> Any:
        seen.append(args[9])
        return real(*args, **kw)

    monkeypatch.setattr(controller_module, "solve_mpc", spy)
    for _ in range(2):
        ctl.act(torch.tensor([0.0], dtype=DT))
    assert len(seen) == 2 and all(o is options for o in seen)
