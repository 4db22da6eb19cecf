"""Hand-made map_elites learn jobs (the strategy's tests, the damage views' and the report's): a toy walker whose
duty factors are its first two gait parameters, the orchestrator's model store, and a loop of learn jobs."""

from __future__ import annotations

import base64
from collections.abc import Sequence

import numpy as np

from robots.biped.card import GAIT_BOUNDS
from schemas.errors import NotFoundError
from schemas.messages import LearnJob, Proposal, TrialRecord, TrialResult
from schemas.specs import ExperimentSpec, TrialSpec
from workers.learner.strategies import TrialData, get_strategy, policy_to_params

DURATION = 2.0
LO = np.array([b[0] for b in GAIT_BOUNDS])
HI = np.array([b[1] for b in GAIT_BOUNDS])


def spec(max_trials: int = 200, **alg: object) -> ExperimentSpec:
    return ExperimentSpec.model_validate({
        "name": "map-test", "robot": {"name": "biped"}, "task": {"name": "walk", "duration_s": DURATION},
        "algorithm": {"kind": "map_elites", "cells": 5, "batch_size": 20, "initial_trials": 20, **alg},
        "budget": {"max_trials": max_trials}, "seed": 4})


def fake_sim(params: Sequence[float]) -> tuple[list[float], float]:
    """A toy walker: its duty factors are its first two parameters scaled to [0, 1]; its score per second peaks
    at the box's centre in the other six."""
    u = (np.asarray(params) - LO) / (HI - LO)
    return [float(u[0]), float(u[1])], float(2.0 - np.sum((u[2:] - 0.5) ** 2))


def run(index: int, trial: TrialSpec, fail: bool = False) -> TrialRecord:
    params = policy_to_params(trial.policy)
    assert params is not None
    desc, score = fake_sim(params)
    result = TrialResult(total_cost=-score * DURATION, success=False, steps=100, interaction_s=DURATION,
                         descriptor=None if fail else desc)
    return TrialRecord(index=index, state="done", spec=trial, result=result)


class Store:
    """The orchestrator's model store: artifacts by (experiment, iteration), with the fetches counted."""

    def __init__(self) -> None:
        self.models: dict[tuple[str, int], bytes] = {}
        self.fetched: list[int] = []

    def keep(self, p: Proposal) -> None:
        if p.model_b64 is not None:
            self.models[("exp", p.iteration)] = base64.b64decode(p.model_b64)

    def fetch(self, experiment_id: str, iteration: int) -> bytes:
        self.fetched.append(iteration)
        if (experiment_id, iteration) not in self.models:
            raise NotFoundError(f"no model of iteration {iteration}")
        return self.models[(experiment_id, iteration)]

    def data(self) -> TrialData:
        return TrialData(fetch=lambda i: b"", fetch_model=self.fetch)


def job(s: ExperimentSpec, trials: list[TrialRecord], iteration: int) -> LearnJob:
    return LearnJob(experiment_id="exp", iteration=iteration, spec=s, trials=trials,
                    remaining_trials=s.budget.max_trials - len(trials))


def loop(s: ExperimentSpec, store: Store, jobs: int, fail_every: int = 0) -> tuple[list[TrialRecord], list[Proposal]]:
    strategy = get_strategy("map_elites")
    trials: list[TrialRecord] = []
    proposals = []
    for it in range(jobs):
        p = strategy.propose(job(s, list(trials), it), store.data())
        store.keep(p)
        proposals.append(p)
        for t in p.trials:
            trials.append(run(len(trials), t, fail=bool(fail_every) and len(trials) % fail_every == 0))
        if p.stop:
            break
    return trials, proposals
