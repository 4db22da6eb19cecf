"""A PILCO policy's parameters in a trial spec: the JSON learners send validates, shapes and values are checked."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from pydantic import ValidationError

from schemas.policy_params import LinearPolicyParams, RBFPolicyParams
from schemas.specs import PilcoPolicySpec, TrialSpec

# S = 4 states, angle 2: the policy input has Dp = 5 entries; U = 1 action; N = 2 basis functions
RBF: dict[str, Any] = {"type": "rbf", "version": 1, "state_dim": 4, "angle_idx": [2], "u_max": [10.0],
                       "centres": [[0.0, 0.1, 0.2, 0.3, 0.4], [1.0, 1.1, 1.2, 1.3, 1.4]], "targets": [[0.5], [-0.5]],
                       "log_lengthscales": [[0.0]] * 5, "log_signal_std": [0.0], "log_noise_std": [-4.6]}
LINEAR: dict[str, Any] = {"type": "linear", "version": 1, "state_dim": 4, "angle_idx": [2], "u_max": [10.0],
                          "W": [[0.1, 0.2, 0.3, 0.4, 0.5]], "b": [0.0]}


@pytest.mark.parametrize("params", [RBF, LINEAR], ids=["rbf", "linear"])
def test_the_json_learners_send_validates_and_comes_back_unchanged(params: dict[str, Any]) -> None:
    trial = TrialSpec.model_validate({"policy": {"kind": "pilco", "params": params}, "seed": 1})
    assert isinstance(trial.policy, PilcoPolicySpec)
    assert isinstance(trial.policy.params, RBFPolicyParams if params["type"] == "rbf" else LinearPolicyParams)
    assert trial.policy.params.input_dim == 5 and trial.policy.params.action_dim == 1
    text = trial.model_dump_json()
    assert json.loads(text)["policy"]["params"] == params  # key for key, in the same order
    assert list(json.loads(text)["policy"]["params"]) == list(params)
    assert TrialSpec.model_validate_json(text) == trial
    legacy = {k: v for k, v in params.items() if k != "version"}  # the version has a default
    assert PilcoPolicySpec(params=legacy).params == trial.policy.params


@pytest.mark.parametrize(
    ("over", "match"),
    [
        ({"centres": [[0.0, 1.0]]}, r"centres must have shape \(1, 5\), got \(1, 2\)"),
        ({"centres": [[0.0] * 5, [0.0] * 4]}, "centres must have shape .* got ragged rows"),
        ({"targets": [[0.5]]}, r"targets must have shape \(2, 1\), got \(1, 1\)"),
        ({"log_lengthscales": [[0.0]] * 4}, r"log_lengthscales must have shape \(5, 1\)"),
        ({"log_noise_std": [0.0, 0.0]}, r"log_noise_std must have shape \(1,\)"),
        ({"u_max": [10.0, 10.0]}, "targets must have shape"),
        ({"u_max": [-1.0]}, "u_max must be positive"),
        ({"u_max": []}, "u_max"),
        ({"state_dim": 0}, "state_dim"),
        ({"angle_idx": [2, 2]}, "angle_idx must be unique"),
        ({"angle_idx": [4]}, r"angle_idx entries must lie in \[0, 4\)"),
        ({"targets": [[math.nan], [0.0]]}, "finite number"),
        ({"log_signal_std": [math.inf]}, "finite number"),
        ({"log_lengthscales": "wide"}, "invalid: log_lengthscales: Input should be a valid list"),
        ({"version": 2}, "version"),
        ({"weights": [[0.5]]}, "Extra inputs are not permitted"),
    ],
)
def test_bad_rbf_params_are_refused_with_the_reason(over: dict[str, Any], match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        PilcoPolicySpec(params=RBF | over)


def test_bad_linear_params_and_types_are_refused() -> None:
    with pytest.raises(ValidationError, match=r"W must have shape \(1, 5\), got \(1, 2\)"):
        PilcoPolicySpec(params=LINEAR | {"W": [[1.0, 2.0]]})
    with pytest.raises(ValidationError, match=r"b must have shape \(1,\)"):
        PilcoPolicySpec(params=LINEAR | {"b": []})
    with pytest.raises(ValidationError, match=r"params\.type must be 'rbf' or 'linear', got 'mlp'"):
        PilcoPolicySpec(params={"type": "mlp"})
    with pytest.raises(ValidationError, match=r"of type 'rbf' lacks keys \['state_dim', 'angle_idx', 'u_max', "):
        PilcoPolicySpec(params={"type": "rbf"})
    with pytest.raises(ValidationError, match="lacks keys"):  # the fuzzer's old malformed example
        PilcoPolicySpec(params={"type": "rbf", "centres": [[0.0] * 4], "weights": [[0.5]],
                                "log_lengthscales": [0.0] * 4})
