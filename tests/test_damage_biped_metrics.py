"""The damage benchmark's pure metrics (benchmarks/damage_biped.py) on hand-made records: the fresh-start check,
trials to recovery, the per-damage figures, the ITE targets, the map curve and the workers' busy fraction."""

from __future__ import annotations

import pytest

from benchmarks.damage_metrics import (
    best_by_performance,
    busy_fraction,
    eval_seeds,
    ite_targets,
    map_curve,
    method_figures,
    trials_to_recover,
    walk_check,
)


def test_walk_check_counts_walks_and_zeroes_the_speed_of_a_start_not_walked() -> None:
    c = walk_check([(True, 1.0), (True, 2.0), (False, 3.0), (True, 1.5), (True, -0.5)])
    assert c["walks"] == 4 and c["recovered"]
    assert c["robust_speed_m_s"] == pytest.approx((1.0 + 2.0 + 0.0 + 1.5 + 0.0) / 5)  # a walk backwards counts 0
    assert not walk_check([(True, 1.0)] * 3 + [(False, 1.0)] * 2)["recovered"]  # 3 of 5 is not enough
    with pytest.raises(ValueError, match="at least one start"):
        walk_check([])


def test_trials_to_recover_is_the_first_recovered_check_in_trial_order() -> None:
    checks = [{"trials": 7, "recovered": True, "robust_speed_m_s": 0.9},
              {"trials": 2, "recovered": False, "robust_speed_m_s": 0.1},
              {"trials": 4, "recovered": True, "robust_speed_m_s": 0.8}]
    assert trials_to_recover(checks) == (4, 0.8)
    assert trials_to_recover(checks[1:2]) == (None, None)


def test_best_by_performance_keeps_the_first_best_on_ties() -> None:
    out = best_by_performance([0.5, 0.2, 0.5, 0.9], [[1.0], [2.0], [3.0], [4.0]])
    assert out == [[1.0], [1.0], [1.0], [4.0]]


def test_method_figures_counts_never_as_infinite_in_the_median_and_pairs_speeds_by_seed() -> None:
    runs = [{"seed": 0, "trials_to_recover": 1, "recovered_speed_m_s": 1.0},
            {"seed": 1, "trials_to_recover": 12, "recovered_speed_m_s": 0.5},
            {"seed": 2, "trials_to_recover": None, "recovered_speed_m_s": None}]
    f = method_figures(runs, {0: 2.0, 1: 1.0, 2: 1.0})
    assert f["recovered"] == 2 and f["recovered_within"] == 1  # 12 > 10
    assert f["median_trials"] == 12.0  # sorted 1, 12, never
    assert f["speed_ratios"] == [0.5, 0.5] and f["median_speed_ratio"] == 0.5
    never = method_figures(runs[1:], {1: 1.0, 2: 1.0})
    assert never["median_trials"] is None  # half never recovered: the median is never
    with pytest.raises(ValueError):
        method_figures([], {})


def test_ite_targets_hit_and_miss_per_damage_and_over_all() -> None:
    hit = {"seeds": 10, "recovered_within": 9, "median_trials": 5.0, "median_speed_ratio": 0.7}
    miss = dict(hit, recovered_within=8)
    slow = dict(hit, median_speed_ratio=0.69)
    t = ite_targets({"a": hit, "b": miss, "c": slow})
    assert t["a"] == {"within_10": True, "need_within_10": 9, "median_le_5": True, "speed_ge_70pct": True}
    assert not t["b"]["within_10"] and t["b"]["median_le_5"]
    assert not t["c"]["speed_ge_70pct"]
    assert t["all"] == {"within_10": False, "median_le_5": True, "speed_ge_70pct": False}
    two = ite_targets({"a": dict(hit, seeds=2, recovered_within=1)})  # 9 of 10 rounds up to 2 of 2
    assert two["a"]["need_within_10"] == 2 and not two["a"]["within_10"]
    assert not ite_targets({"a": dict(hit, median_trials=None)})["a"]["median_le_5"]


def test_map_curve_and_busy_fraction() -> None:
    diags = [{"filled_niches": 0.0, "qd_score": 0.0}, {"evaluations": 200.0, "filled_niches": 37.0,
                                                       "qd_score": 301.25, "best_performance": 2.5}]
    assert map_curve(diags) == [{"evaluations": 200, "filled_niches": 37, "qd_score": 301.25,
                                 "best_performance": 2.5}]
    samples = [{"w0": True, "w1": False}, {"w0": True, "w1": True}, {"w0": False}]
    assert busy_fraction(samples) == {"w0": round(2 / 3, 4), "w1": 0.5}


def test_eval_seeds_are_disjoint_across_adaptation_seeds() -> None:
    seen = [s for seed in range(20) for s in eval_seeds(seed)]
    assert len(seen) == len(set(seen)) == 100
