"""Hand-made ITE learn jobs (the ite strategy's tests, the damage views' and the report's): a 5 x 5 map of the
biped's duty factors, the spec that adapts from it, jobs and finished trials."""

from __future__ import annotations

import hashlib

import numpy as np

from robots.biped.card import GAIT_BOUNDS
from schemas.messages import LearnJob, NamedModelRef, Proposal, TrialRecord, TrialResult
from schemas.specs import ExperimentSpec, GaitPolicySpec
from workers.algorithms import qd
from workers.learner.strategies import TrialData, policy_to_params
from workers.model_artifacts import archive_to_bytes

DURATION = 2.0
LO = np.array([b[0] for b in GAIT_BOUNDS])
HI = np.array([b[1] for b in GAIT_BOUNDS])


def hand_map() -> qd.Archive:
    """A 5 x 5 map over the duty factors with 9 filled niches; niche (3, 3) is the best (1.8 per second)."""
    archive = qd.Archive([0.0, 0.0], [1.0, 1.0], 5, LO, HI)
    cells = [(1, 1), (1, 3), (3, 1), (3, 3), (2, 2), (0, 4), (4, 0), (4, 4), (0, 0)]
    perf = [1.2, 1.3, 1.1, 1.8, 1.5, 0.9, 0.8, 1.6, 0.5]
    desc = [[(i + 0.5) / 5, (j + 0.5) / 5] for i, j in cells]
    params = [list(LO + (HI - LO) * (0.1 + 0.08 * k)) for k in range(len(cells))]
    archive.insert(params, desc, perf)
    return archive


def setup(archive: qd.Archive | None = None, blob: bytes | None = None,
          **alg: object) -> tuple[ExperimentSpec, NamedModelRef, TrialData]:
    data = blob if blob is not None else archive_to_bytes(archive if archive is not None else hand_map())
    ref = NamedModelRef(name="walks", experiment_id="map-exp", iteration=7, sha256=hashlib.sha256(data).hexdigest(),
                        size=len(data))
    s = ExperimentSpec.model_validate({
        "name": "adapt", "robot": {"name": "biped", "strength_knee_left": 0.3},
        "task": {"name": "walk", "duration_s": DURATION}, "algorithm": {"kind": "ite", **alg},
        "model": {"meta": "walks"}, "budget": {"max_trials": 20}})
    fetch = TrialData(fetch=lambda i: b"", fetch_model=lambda e, i: data if (e, i) == ("map-exp", 7) else b"")
    return s, ref, fetch


def job(s: ExperimentSpec, ref: NamedModelRef | None, trials: list[TrialRecord]) -> LearnJob:
    return LearnJob(experiment_id="adapt-exp", iteration=len(trials), spec=s, trials=trials,
                    remaining_trials=s.budget.max_trials - len(trials), base_model=ref)


def ran(p: Proposal, index: int, real: float) -> TrialRecord:
    (t,) = p.trials
    return TrialRecord(index=index, state="done", spec=t, result=TrialResult(
        total_cost=-real * DURATION, success=False, steps=100, interaction_s=DURATION, descriptor=[0.5, 0.5]))


def gait(p: Proposal) -> list[float]:
    (t,) = p.trials
    assert isinstance(t.policy, GaitPolicySpec)
    params = policy_to_params(t.policy)
    assert params is not None
    return params
