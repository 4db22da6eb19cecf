"""The ite strategy on a hand-made map: the map's best niche first, the GP updated from the real trials (against
M-BOA run by hand), Cully's stop, the budget, and the refusals."""

from __future__ import annotations

import pytest

from schemas.messages import TrialRecord
from tests.helpers.ite_jobs import HI, LO, gait, hand_map, job, ran, setup
from workers.algorithms import qd
from workers.learner.strategies import StrategyError, get_strategy


def test_ite_tries_the_best_niche_first_updates_and_stops() -> None:
    archive = hand_map()
    s, ref, data = setup(archive, lengthscale=0.15)  # Cully's 0.4 would tie all nine niches of this small map
    idx, params, desc, perf = archive.elites()
    strategy = get_strategy("ite")
    first = strategy.propose(job(s, ref, []), data)
    best = archive.best()
    assert gait(first) == params[list(idx).index(best)].tolist()
    d = first.diagnostics
    assert d["chosen_niche"] == best and d["predicted_mean"] == 1.8 and d["posterior_max"] == 1.8
    assert d["predicted_std"] == 1.0 and d["trials_observed"] == 0 and "last_real" not in d

    # the damage halves that gait: the GP lowers it and its neighbours, and the next niche is another one
    # the map's box is [0, 1]^2: its scaled descriptors are its descriptors
    reference = qd.MBOA(desc, perf, lengthscale=0.15)
    reference.observe(reference.next(), 0.9)
    trials = [ran(first, 0, 0.9)]
    second = strategy.propose(job(s, ref, trials), data)
    d = second.diagnostics
    mean, std = reference.posterior()
    row = reference.next()
    assert d["chosen_niche"] == idx[row] != best and gait(second) == params[row].tolist()
    assert d["predicted_mean"] == pytest.approx(mean[row], rel=1e-12)
    assert d["predicted_std"] == pytest.approx(std[row], rel=1e-12)
    assert d["posterior_max"] == pytest.approx(mean.max(), rel=1e-12) and mean.max() < 1.8
    assert (d["last_niche"], d["last_real"], d["last_predicted_mean"]) == (best, 0.9, 1.8)
    assert d["last_error"] == pytest.approx(0.9 - 1.8) and d["best_real"] == 0.9 and not second.stop

    # that niche walks well on the damaged robot: reaching 0.9 of the posterior max stops the adaptation
    trials.append(ran(second, 1, 0.95 * mean.max()))
    third = strategy.propose(job(s, ref, trials), data)
    assert third.stop and third.trials == [] and third.message.startswith("ite: adapted (best real")
    assert third.diagnostics["best_niche"] == idx[row] and third.diagnostics["trials_observed"] == 2


def test_ite_stops_at_its_budget_and_skips_failed_trials() -> None:
    s, ref, data = setup(max_trials=2)
    strategy = get_strategy("ite")
    trials: list[TrialRecord] = []
    p = strategy.propose(job(s, ref, trials), data)
    trials.append(ran(p, 0, -3.0).model_copy(update={"state": "failed", "failure_reason": "diverged"}))
    p = strategy.propose(job(s, ref, trials), data)
    assert p.diagnostics["excluded"] == 1 and p.diagnostics["trials_observed"] == 0 and not p.stop
    for k in (1, 2):
        trials.append(ran(p, k, -3.0))
        p = strategy.propose(job(s, ref, trials), data)
    assert p.stop and "the budget of 2" in p.message and p.diagnostics["trials_observed"] == 2


def test_ite_refuses_what_is_not_a_map_of_this_robot() -> None:
    s, ref, data = setup()
    with pytest.raises(StrategyError, match="names none"):
        get_strategy("ite").propose(job(s, None, []), data)
    with pytest.raises(StrategyError, match="fetches models"):
        get_strategy("ite").propose(job(s, ref, []), None)
    s, ref, data = setup(blob=b"a GP, not a map")
    with pytest.raises(StrategyError, match="'walks' is not a behaviour map"):
        get_strategy("ite").propose(job(s, ref, []), data)
    three = qd.Archive([0.0] * 3, [1.0] * 3, 3, LO, HI)
    three.insert([list(LO)], [[0.5] * 3], [1.0])
    s, ref, data = setup(three)
    with pytest.raises(StrategyError, match="has 3 descriptor dim\\(s\\) and 8 parameters; biped reports 2"):
        get_strategy("ite").propose(job(s, ref, []), data)
    s, ref, data = setup(qd.Archive([0.0, 0.0], [1.0, 1.0], 3, LO, HI))
    with pytest.raises(StrategyError, match="no filled niche"):
        get_strategy("ite").propose(job(s, ref, []), data)
