"""A proposal's predictions: each variant round-trips, unknown kinds and NaN are refused, stored dicts load."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

import schemas.base
from schemas.messages import Proposal
from schemas.predictions import (
    KINDS,
    BOPredictions,
    BOSlices,
    FirstPlan,
    Incumbent,
    LatentEmbeddings,
    LatentPlan,
    NoPredictions,
    PolicyPrediction,
    SearchPredictions,
    legacy_kind,
)

MEANS = [[0.0, 0.0], [0.1, -0.2], [0.3, -0.1]]
COVS = [[[0.01, 0.0], [0.0, 0.02]], [[0.04, 0.001], [0.001, 0.05]], [[0.09, 0.0], [0.0, 0.16]]]
STDS = [[0.1, math.sqrt(0.02)], [0.2, math.sqrt(0.05)], [0.3, 0.4]]
TRAJECTORY: dict[str, Any] = {"means": MEANS, "covs": COVS, "stds": STDS, "expected_costs": [0.9, 0.8], "dt": 0.1,
                              "state_names": ["x", "theta"]}
PLAN: dict[str, Any] = {**TRAJECTORY, "controls": [[1.0], [-2.0]], "feasible": True}
LATENTS: dict[str, Any] = {"means": [[0.1, 0.2], [-0.3, 0.4]], "vars": [[0.01, 0.02], [0.03, 0.04]],
                           "labels": ["pole_mass=0.4", "pole_mass=0.8"], "solved": [True, False]}
SLICE_DIM: dict[str, Any] = {"index": 0, "low": -1.0, "high": 1.0, "x": [-1.0, 0.0, 1.0],
                             "mean_cost": [2.0, None, 1.5], "std_cost": [0.1, 0.2, 0.1],
                             "acquisition": [None, None, None]}
SLICES: dict[str, Any] = {"incumbent": [0.0], "incumbent_mean_cost": 1.2, "points": 3, "dims": [SLICE_DIM]}

# What learners before the union sent and the orchestrator stored (untagged, but GP-MPC's plan): the
# entries the strategies wrote, key for key.
OLD_PREDICTIONS: dict[str, tuple[dict[str, Any], str]] = {
    "random first trials": ({}, "none"),
    "pilco": (TRAJECTORY, "trajectory"),
    "gpmpc": ({"kind": "gpmpc-first-plan", **PLAN}, "gpmpc-first-plan"),
    "gpmpc_meta, mode meta": ({"kind": "gpmpc-first-plan", **PLAN, "latents": LATENTS}, "latent-plan"),
    "gpmpc_meta, independent": ({"kind": "gpmpc-first-plan", **PLAN}, "gpmpc-first-plan"),
    "random search": ({"incumbent": {"trial_index": 3, "params": [0.5, 1.0], "cost": 12.5},
                       "candidates": [[0.1, 0.2], [0.3, 0.4]]}, "search"),
    "random search, survivors": ({"incumbent": {"trial_index": 2, "trial_indices": [2, 5], "params": [0.5],
                                                "cost": 3.0, "starts": 2},
                                  "candidates": [[0.7]], "confirm": [[0.5]]}, "search"),
    "bo, first Sobol design": ({"candidates": [[0.1, 0.2]]}, "search"),
    "bo": ({"incumbent": {"trial_index": 0, "params": [0.0], "cost": 1.0, "posterior_mean_cost": 1.1},
            "acquisition": "qlognei", "candidates": [[0.4]], "posterior_mean_cost": [0.9],
            "posterior_std_cost": [0.3], "posterior_mean_survival": [0.8], "slices": SLICES}, "bo"),
    "bo, slices failed": ({"incumbent": {"trial_index": 0, "params": [0.0], "cost": 1.0, "posterior_mean_cost": 1.1},
                          "acquisition": "ucb", "candidates": [[0.4]], "posterior_mean_cost": [0.9],
                          "posterior_std_cost": [0.3], "slices": {"error": "RuntimeError: boom", "dims": []}}, "bo"),
}


def stored(predictions: dict[str, Any]) -> str:
    """A proposal row's body as an older orchestrator stored it."""
    return json.dumps({"iteration": 1, "trials": [], "stop": False, "message": "", "expected_cost_before": None,
                       "expected_cost_after": None, "diagnostics": {"n": 1.0}, "predictions": predictions,
                       "model_b64": None})


@pytest.mark.parametrize("name", sorted(OLD_PREDICTIONS))
def test_stored_proposals_of_an_older_version_load(name: str) -> None:
    old, kind = OLD_PREDICTIONS[name]
    p = Proposal.model_validate_json(stored(old))
    assert p.predictions.kind == kind
    back = p.model_dump(mode="json")["predictions"]
    assert back == {**old, "kind": kind}  # nothing lost, nothing added but the kind
    assert Proposal.model_validate_json(p.model_dump_json()) == p  # and the tagged form loads again
    assert legacy_kind({k: v for k, v in old.items() if k != "kind"}) == (kind if kind != "gpmpc-first-plan"
                                                                        else "trajectory")


VARIANTS = [
    NoPredictions(),
    PolicyPrediction.model_validate(TRAJECTORY),
    FirstPlan.model_validate(PLAN),
    LatentPlan.model_validate({**PLAN, "latents": LATENTS}),
    SearchPredictions(candidates=[[1.0]], incumbent=Incumbent(trial_index=0, params=[1.0], cost=2.0)),
    BOPredictions(candidates=[[1.0]], acquisition="qlognei", posterior_mean_cost=[1.0], posterior_std_cost=[0.5],
                  slices=BOSlices.model_validate(SLICES)),
]


@pytest.mark.parametrize("prediction", VARIANTS, ids=lambda v: v.kind)
def test_each_variant_round_trips(prediction: Any) -> None:
    p = Proposal(iteration=2, trials=[], predictions=prediction)
    again = Proposal.model_validate_json(p.model_dump_json())
    assert again == p and type(again.predictions) is type(prediction)
    assert json.loads(p.model_dump_json())["predictions"]["kind"] == prediction.kind
    assert Proposal.model_validate(p.model_dump()) == p


def test_every_kind_has_a_variant() -> None:
    assert {v.kind for v in VARIANTS} == KINDS
    assert Proposal(iteration=0, trials=[]).predictions == NoPredictions()
    assert json.loads(Proposal(iteration=0, trials=[]).model_dump_json())["predictions"] == {"kind": "none"}


def test_optional_entries_left_out_stay_out_of_the_json() -> None:
    inc = Incumbent(trial_index=1, params=[0.5], cost=3.0)
    assert inc.model_dump() == {"trial_index": 1, "params": [0.5], "cost": 3.0}
    inc.posterior_mean_cost = 2.5
    assert inc.model_dump() == {"trial_index": 1, "params": [0.5], "cost": 3.0, "posterior_mean_cost": 2.5}
    assert BOSlices(error="no slices", dims=[]).model_dump() == {"error": "no slices", "dims": []}


def test_an_unknown_kind_is_refused_with_the_known_ones() -> None:
    with pytest.raises(ValidationError, match=r"tag 'forecast'.*expected tags: 'none', 'trajectory'"):
        Proposal.model_validate({"iteration": 0, "trials": [], "predictions": {"kind": "forecast", **TRAJECTORY}})
    with pytest.raises(ValidationError, match=r"without a kind of no known shape \(keys \['mean', 'note'\]"):
        Proposal.model_validate({"iteration": 0, "trials": [], "predictions": {"mean": [[1.0]], "note": "x"}})
    with pytest.raises(ValidationError, match="Extra inputs are not permitted"):  # a variant is closed too
        Proposal.model_validate({"iteration": 0, "trials": [], "predictions": {**TRAJECTORY, "extra": 1}})


@pytest.mark.parametrize("where", ["means", "expected_costs", "latents", "slices", "incumbent"])
def test_nan_is_refused_everywhere(where: str) -> None:
    nan = float("nan")
    docs = {"means": {**TRAJECTORY, "means": [[nan, 0.0], *MEANS[1:]]},
            "expected_costs": {**TRAJECTORY, "expected_costs": [nan, 0.0]},
            "latents": {"kind": "latent-plan", **PLAN, "latents": {**LATENTS, "vars": [[nan, 0.0], [0.0, 0.0]]}},
            "slices": {"kind": "bo", "candidates": [], "slices": {**SLICES, "dims": [{**SLICE_DIM, "low": nan}]}},
            "incumbent": {"candidates": [], "incumbent": {"trial_index": 0, "params": [nan], "cost": 1.0}}}
    with pytest.raises(ValidationError, match="finite number"):
        Proposal.model_validate({"iteration": 0, "trials": [], "predictions": docs[where]})
    with pytest.raises(ValidationError, match="finite number"):  # from the wire too
        Proposal.model_validate_json(stored(docs[where]).replace("NaN", "Infinity"))


def test_shapes_are_checked() -> None:
    with pytest.raises(ValidationError, match="means is ragged"):
        PolicyPrediction.model_validate({**TRAJECTORY, "means": [[0.0, 0.0], [0.1]]})
    with pytest.raises(ValidationError, match="stds has shape"):
        PolicyPrediction.model_validate({**TRAJECTORY, "stds": STDS[:2]})
    with pytest.raises(ValidationError, match="covs must be 3 matrices of 2 x 2"):
        PolicyPrediction.model_validate({**TRAJECTORY, "covs": [c[:1] for c in COVS]})
    with pytest.raises(ValidationError, match="needs covs or stds"):
        PolicyPrediction.model_validate({k: v for k, v in TRAJECTORY.items() if k not in ("covs", "stds")})
    with pytest.raises(ValidationError, match=r"latents\.vars has shape"):
        LatentEmbeddings.model_validate({**LATENTS, "vars": [[0.1]]})
    with pytest.raises(ValidationError, match="must not be negative"):
        LatentEmbeddings.model_validate({**LATENTS, "vars": [[-0.1, 0.0], [0.0, 0.0]]})
    with pytest.raises(ValidationError, match="differ in length"):
        BOSlices.model_validate({**SLICES, "dims": [{**SLICE_DIM, "x": [0.0]}]})


def test_std_devs_from_either_form() -> None:
    with_stds = PolicyPrediction.model_validate(TRAJECTORY)
    from_covs = PolicyPrediction.model_validate({k: v for k, v in TRAJECTORY.items() if k != "stds"})
    assert np.allclose(from_covs.std_devs(), with_stds.std_devs())
    clipped = PolicyPrediction.model_validate({**TRAJECTORY, "stds": None,
                                               "covs": [[[-1e-12, 0.0], [0.0, 4.0]]] * 3})
    assert clipped.std_devs() == [[0.0, 2.0]] * 3


def test_the_size_cap_still_holds(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(schemas.base, "MAX_JSON_ITEMS", 20)
    with pytest.raises(ValidationError, match="holds more than 20 entries"):
        Proposal(iteration=0, trials=[], predictions=PolicyPrediction.model_validate(TRAJECTORY))
    Proposal(iteration=0, trials=[], predictions=SearchPredictions(candidates=[[1.0]]))
