"""The map_elites strategy on hand-made trials: the archive grows across learn jobs through its model artifact,
equals the archive rebuilt from every trial, keeps elites, keeps the last trial back, and the card checks."""

from __future__ import annotations

import numpy as np
import pytest

from orchestrator.server.limits import Limits
from robots import cards
from robots.biped.card import DESCRIPTOR_HIGH, DESCRIPTOR_LOW, GAIT_BOUNDS
from robots.cards import spec_problems
from schemas.qd import MAX_QD_BATCH, MAX_QD_PARAMS, IteConfig, MapElitesConfig
from schemas.robots import DescriptorCard, PolicyCard, RobotCard
from schemas.specs import ExperimentSpec, GaitPolicySpec
from tests.helpers.map_elites_jobs import DURATION, HI, LO, Store, job, loop, spec
from tests.robots.pendulum.card import PendulumConfig
from tests.robots.pendulum.card import card as pendulum_card
from workers.algorithms import qd
from workers.learner.strategies import StrategyError, TrialData, get_strategy, policy_to_params
from workers.learner.strategies.map_elites import performance
from workers.model_artifacts import archive_from_bytes, archive_to_bytes


def test_the_archive_grows_across_learn_jobs_through_its_artifact() -> None:
    s, store = spec(), Store()
    trials, proposals = loop(s, store, 6)
    assert [len(p.trials) for p in proposals] == [20] * 6
    assert all(isinstance(t.spec.policy, GaitPolicySpec) for t in trials)
    # the first job drew the random batch and shipped nothing (nothing was evaluated yet); then offspring
    assert proposals[0].model_b64 is None and proposals[0].diagnostics["random_trials"] == 20
    assert all(p.diagnostics["offspring_trials"] == 20 for p in proposals[1:])
    # each job from the third on loaded the archive of the job before it
    assert store.fetched == [1, 2, 3, 4]
    filled = [p.diagnostics["filled_niches"] for p in proposals[1:]]
    qd_score = [p.diagnostics["qd_score"] for p in proposals[1:]]
    best = [p.diagnostics["best_performance"] for p in proposals[1:]]
    assert filled == sorted(filled) and filled[-1] > filled[0] and filled[-1] <= 25
    assert qd_score == sorted(qd_score) and best == sorted(best) and qd_score[-1] > qd_score[0]
    assert [p.diagnostics["inserted"] for p in proposals[1:]] == [20.0] * 5
    last = archive_from_bytes(store.models[("exp", 5)])  # holds every trial proposed before iteration 5
    assert last.niches == 25 and (last.lo == DESCRIPTOR_LOW).all() and (last.hi == DESCRIPTOR_HIGH).all()
    assert (last.param_lo == LO).all() and (last.param_hi == HI).all()
    # elitism: each niche holds the best of the trials whose descriptor falls in it
    seen = [t for t in trials if t.spec.iteration < 5]
    desc = np.array([t.result.descriptor for t in seen if t.result is not None])
    perf = np.array([performance(t.result, DURATION) for t in seen if t.result is not None])
    cells = last.cell_of(desc)
    idx, _, _, elite_perf = last.elites()
    assert set(idx.tolist()) == set(cells.tolist())
    for c, p in zip(idx, elite_perf, strict=True):
        assert p == perf[cells == c].max()


def test_the_incremental_archive_equals_the_one_rebuilt_from_every_trial() -> None:
    s, store = spec(), Store()
    trials, _ = loop(s, store, 4)
    rebuilt = get_strategy("map_elites").propose(job(s, trials, 4), TrialData(fetch=lambda i: b""))  # no fetcher
    fetched = get_strategy("map_elites").propose(job(s, trials, 4), store.data())
    assert rebuilt.model_b64 == fetched.model_b64 and store.fetched[-1] == 3
    assert rebuilt.trials == fetched.trials  # the same job, the same answer


def test_the_last_trial_stays_back_for_the_job_that_ships_the_final_map() -> None:
    s, store = spec(max_trials=45), Store()
    trials, proposals = loop(s, store, 10)
    assert [len(p.trials) for p in proposals] == [20, 20, 4, 0] and len(trials) == 44
    final = proposals[-1]
    assert final.stop and final.model_b64 is not None and "the map is final" in final.message
    assert final.diagnostics["inserted"] == 4 and final.diagnostics["evaluations"] == 44


def test_failed_and_descriptorless_trials_are_left_out() -> None:
    s, store = spec(), Store()
    trials, proposals = loop(s, store, 3, fail_every=4)
    assert proposals[1].diagnostics["excluded"] == 5 and proposals[1].diagnostics["inserted"] == 15
    trials[1] = trials[1].model_copy(update={"state": "failed", "failure_reason": "worker lost"})
    p = get_strategy("map_elites").propose(job(s, trials, 3), TrialData(fetch=lambda i: b""))
    assert len(trials) == 60 and p.diagnostics["excluded"] == 15 + 1 and p.diagnostics["inserted"] == 44


def test_gaussian_variation_and_bounds_of_the_spec() -> None:
    box = [[lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo)] for lo, hi in GAIT_BOUNDS]
    s, store = spec(variation="gaussian", bounds=box), Store()
    trials, proposals = loop(s, store, 3)
    X, B = np.array([policy_to_params(t.spec.policy) for t in trials]), np.array(box)
    assert np.all((X - B[:, 0] >= 0) & (B[:, 1] - X >= 0))
    assert proposals[2].diagnostics["offspring_trials"] == 20


def test_an_archive_of_another_grid_is_refused() -> None:
    s, store = spec(), Store()
    loop(s, store, 2)
    other = qd.Archive(DESCRIPTOR_LOW, DESCRIPTOR_HIGH, 4, LO, HI)
    other.insert([list((LO + HI) / 2)], [[0.5, 0.5]], [1.0])
    store.models[("exp", 1)] = archive_to_bytes(other)
    with pytest.raises(StrategyError, match="has grid \\(4, 4\\) over another box"):
        get_strategy("map_elites").propose(job(s, [], 2), store.data())
    store.models[("exp", 1)] = b"not safetensors"
    with pytest.raises(StrategyError, match="the archive of iteration 1 does not load"):
        get_strategy("map_elites").propose(job(s, [], 2), store.data())


def test_config_defaults_are_those_of_the_numerics() -> None:
    m, i = MapElitesConfig(), IteConfig()
    assert (m.cells, m.batch_size, m.variation) == (20, 200, "iso_line_dd")
    assert (m.sigma_iso, m.sigma_line, m.sigma) == (qd.SIGMA_ISO, qd.SIGMA_LINE, qd.SIGMA_GAUSS)
    assert (i.lengthscale, i.signal_variance, i.noise) == (qd.ITE_LENGTHSCALE, qd.ITE_SIGNAL_VARIANCE, qd.ITE_NOISE)
    assert (i.kappa, i.alpha, i.max_trials) == (qd.ITE_KAPPA, qd.ITE_ALPHA, qd.ITE_BUDGET)
    assert (cards.MAX_QD_NICHES, cards.MAX_QD_DIMS, MAX_QD_PARAMS) == (qd.MAX_NICHES, qd.MAX_DESCRIPTOR_DIMS,
                                                                      qd.MAX_PARAMS)
    assert Limits().max_proposal_trials == MAX_QD_BATCH


def problems(robot: str, task: str, alg: dict[str, object], **over: object) -> list[str]:
    return spec_problems(ExperimentSpec.model_validate({"name": "x", "robot": {"name": robot}, "task": {"name": task},
                                                        "algorithm": alg, **over}))


def test_the_card_checks_refuse_what_cannot_make_or_use_a_map() -> None:
    assert problems("biped", "walk", {"kind": "map_elites"}) == []
    assert problems("biped", "walk", {"kind": "ite"}, model={"meta": "m"}) == []
    (line,) = problems("cartpole", "balance", {"kind": "map_elites"})
    assert line == ("algorithm.kind: map_elites maps gaits over a behaviour descriptor; cartpole has no behaviour "
                    "descriptor (robots with both: biped)")
    assert problems("arm", "reach", {"kind": "ite"}, model={"meta": "m"})[0].startswith("algorithm.kind: ite maps")
    assert problems("biped", "walk", {"kind": "map_elites", "bounds": [[0, 1]] * 3}) == [
        "algorithm.bounds: algorithm.bounds has 3 entries; the gait controller has 8 parameters"]
    assert problems("biped", "walk", {"kind": "map_elites", "cells": 400}) == [
        "algorithm.cells: 400 cells on each of the 2 descriptor dimensions make 160000 niches; at most 100000"]
    assert problems("biped", "walk", {"kind": "map_elites"}, budget={"max_trials": 1})[0].startswith(
        "budget.max_trials: map_elites keeps the last trial")
    assert problems("biped", "walk", {"kind": "ite"}) == [
        "model.meta: ite adapts from a behaviour map: name a map_elites model (model: {meta: NAME})"]


def test_a_task_with_a_cost_model_instead_of_its_own_score_is_refused() -> None:
    def card(config: PendulumConfig) -> RobotCard:  # the pendulum with a descriptor and a gait; swingup has a cost
        gait = PolicyCard(kind="gait", params=[f"p{i}" for i in range(8)], bounds=[(0.0, 1.0)] * 8)
        return pendulum_card(config).model_copy(update={
            "descriptor": DescriptorCard(names=["a", "b"], low=[0.0, 0.0], high=[1.0, 1.0]),
            "policies": [PolicyCard(kind="linear"), gait]})

    cards.register_card(cards.RobotEntry("pendulum", PendulumConfig, card, "tests.robots.pendulum.robot:Pendulum"))
    try:
        assert problems("pendulum", "swingup", {"kind": "map_elites"}) == [
            "task.name: map_elites scores each trial by its task's own score; 'swingup' on pendulum has a cost model "
            "instead (tasks that score trials: none)"]
    finally:
        cards.unregister_card("pendulum")
