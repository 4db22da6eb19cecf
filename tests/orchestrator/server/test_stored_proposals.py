"""Proposals an older orchestrator stored (untagged predictions dicts) load at start-up, typed; a PILCO trial too."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

from schemas.predictions import LatentPlan, NoPredictions, PolicyPrediction, SearchPredictions
from schemas.specs import PilcoPolicySpec
from tests.helpers.engine import Clock, open_engine, propose, tx
from tests.helpers.specs import make_spec

PILCO = {"means": [[0.0, 0.0], [0.1, 0.2]], "covs": [[[0.01, 0.0], [0.0, 0.01]], [[0.02, 0.0], [0.0, 0.03]]],
         "stds": [[0.1, 0.1], [0.14, 0.17]], "expected_costs": [0.9], "dt": 0.1, "state_names": ["x", "theta"]}
META = {"kind": "gpmpc-first-plan", **PILCO, "controls": [[1.0]], "feasible": False,
        "latents": {"means": [[0.1]], "vars": [[0.2]], "labels": ["default"], "solved": [False]}}
SEARCH = {"incumbent": {"trial_index": 0, "params": [0.5], "cost": 2.0}, "candidates": [[0.1]]}
RBF = {"type": "rbf", "version": 1, "state_dim": 2, "angle_idx": [1], "u_max": [5.0], "centres": [[0.0, 0.0, 1.0]],
       "targets": [[0.1]], "log_lengthscales": [[0.0]] * 3, "log_signal_std": [0.0], "log_noise_std": [-4.6]}


def rewrite(db_path: Path, sql: str, *args: object) -> None:
    db = sqlite3.connect(str(db_path))
    db.execute(sql, args)
    db.commit()
    db.close()


def test_proposals_and_pilco_trials_of_an_older_version_load_at_start_up(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    exp = tx(e, e.submit, make_spec(name="old"))
    propose(e, 1)
    body = json.loads(e.store.proposals(exp)[0].body)
    # the predictions as an older learner sent them and an older orchestrator stored them
    old = [json.dumps({**body, "iteration": k, "predictions": p}) for k, p in enumerate([{}, PILCO, META, SEARCH])]
    for k in (1, 2, 3):
        e.store.insert_proposal(exp, k, old[k], 1.0)
    e.store.close()
    db = tmp_path / "gplab.db"
    rewrite(db, "UPDATE proposals SET body=? WHERE experiment_id=? AND iteration=0", old[0], exp)
    rewrite(db, "UPDATE trials SET spec=? WHERE experiment_id=? AND idx=0",
            json.dumps({"policy": {"kind": "pilco", "params": RBF}, "seed": 3, "iteration": 0}), exp)
    e2 = open_engine(tmp_path, Clock())
    assert e2.quarantined == []
    kinds = [type(p.predictions) for p in e2.queries.proposals(exp)]
    assert kinds == [NoPredictions, PolicyPrediction, LatentPlan, SearchPredictions]
    trial = e2.queries.trial_records(exp)[0]
    assert isinstance(trial.spec.policy, PilcoPolicySpec) and trial.spec.policy.params.model_dump() == RBF
