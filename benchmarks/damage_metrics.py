"""The damage benchmark's pure metrics (:mod:`benchmarks.damage_biped`): walks from fresh starts, trials to
recovery, each method's figures, the ITE targets, the map's curve and the workers' busy fraction. No I/O;
``tests/test_damage_biped_metrics.py`` checks them on hand-made records.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from typing import Any

import numpy as np

#: Fresh perturbed starts a recovered gait is judged on, and how many it must walk from.
NEW_STARTS = 5
WALKS_NEEDED = 4
EVAL_SEED_BASE = 20_000  # the platform's trial seeds are 63-bit hashes
#: The targets (issue 26 part 4; never loosened).
TARGETS = {"map_filled_niches": 300, "map_build_minutes": 60.0, "lab_over_raw_rate": 0.8,
           "ite_seeds_recovered_within_10_of_10": 9, "ite_median_trials": 5, "ite_recovered_speed_ratio": 0.7}


def eval_seeds(seed: int) -> list[int]:
    """Trial seeds of the 5 fresh starts that judge recovery for adaptation seed ``seed``."""
    return [EVAL_SEED_BASE + NEW_STARTS * seed + k for k in range(NEW_STARTS)]


def walk_check(outcomes: Sequence[tuple[bool, float]]) -> dict[str, Any]:
    """One gait from the fresh starts: ``outcomes`` are ``(walked, speed m/s)`` per start.

    Returns:
        ``walks`` (starts walked from), ``recovered`` (``walks >= 4``), ``robust_speed_m_s`` (mean speed, a start
        it did not walk from counted 0).
    """
    if not outcomes:
        raise ValueError("walk_check needs the outcome of at least one start")
    walks = sum(1 for w, _ in outcomes if w)
    robust = float(np.mean([max(v, 0.0) if w else 0.0 for w, v in outcomes]))
    return {"walks": walks, "recovered": walks >= WALKS_NEEDED, "robust_speed_m_s": round(robust, 4)}


def trials_to_recover(checks: Sequence[dict[str, Any]]) -> tuple[int | None, float | None]:
    """``(trials, robust speed)`` at the first check that recovered (checks in order of ``trials``), or
    ``(None, None)``."""
    for c in sorted(checks, key=lambda c: c["trials"]):
        if c["recovered"]:
            return int(c["trials"]), float(c["robust_speed_m_s"])
    return None, None


def method_figures(runs: Sequence[dict[str, Any]], reference_speed: dict[int, float], within: int = 10
                   ) -> dict[str, Any]:
    """One method on one damage over its seeds: ``runs`` hold ``seed``, ``trials_to_recover`` (None: never),
    ``recovered_speed_m_s``; ``reference_speed`` the undamaged best gait's robust speed per seed.

    A seed that never recovered counts as never in the median (``None`` when half or more never did).
    """
    if not runs:
        raise ValueError("method_figures needs at least one run")
    trials = [r["trials_to_recover"] for r in runs]
    ranked = sorted(float("inf") if t is None else float(t) for t in trials)
    med = statistics.median(ranked)
    ratios = [r["recovered_speed_m_s"] / reference_speed[r["seed"]] for r in runs
              if r["trials_to_recover"] is not None and reference_speed.get(r["seed"], 0.0) > 0]
    return {"seeds": len(runs), "recovered": sum(t is not None for t in trials),
            "recovered_within": sum(t is not None and t <= within for t in trials), "within": within,
            "trials_to_recover": trials, "median_trials": None if med == float("inf") else med,
            "speed_ratios": [round(v, 4) for v in ratios],
            "median_speed_ratio": round(float(statistics.median(ratios)), 4) if ratios else None}


def ite_targets(by_damage: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The ITE targets per damage and over all, hit or miss: ``by_damage[d]`` is :func:`method_figures` of ITE.

    Within 10 trials in >= 9 of 10 seeds (the same fraction, rounded up, with another number of seeds), median
    <= 5 trials, median recovered speed ratio >= 0.7.
    """
    out: dict[str, Any] = {}
    for d, f in by_damage.items():
        need = -(-TARGETS["ite_seeds_recovered_within_10_of_10"] * f["seeds"] // 10)
        out[d] = {"within_10": f["recovered_within"] >= need, "need_within_10": need,
                  "median_le_5": f["median_trials"] is not None and f["median_trials"] <= TARGETS["ite_median_trials"],
                  "speed_ge_70pct": (f["median_speed_ratio"] is not None
                                     and f["median_speed_ratio"] >= TARGETS["ite_recovered_speed_ratio"])}
    keys = ("within_10", "median_le_5", "speed_ge_70pct")
    out["all"] = {k: bool(out) and all(v[k] for v in out.values()) for k in keys}
    return out


def map_curve(diagnostics: Sequence[dict[str, float]]) -> list[dict[str, float | None]]:
    """Filled niches, QD-score and best performance against evaluations, from a map's proposals' diagnostics
    in order (proposals without ``evaluations`` left out)."""
    return [{"evaluations": int(d["evaluations"]), "filled_niches": int(d["filled_niches"]),
             "qd_score": round(d["qd_score"], 3),
             "best_performance": round(d["best_performance"], 4) if "best_performance" in d else None}
            for d in diagnostics if "evaluations" in d and "filled_niches" in d]


def busy_fraction(samples: Sequence[dict[str, bool]]) -> dict[str, float]:
    """Per worker the fraction of samples (``{worker: busy}``) in which it was busy, over the samples that saw it."""
    seen: dict[str, list[bool]] = {}
    for s in samples:
        for w, b in s.items():
            seen.setdefault(w, []).append(b)
    return {w: round(sum(v) / len(v), 4) for w, v in sorted(seen.items())}


# ---------------------------------------------------------------- simulation in this process


def best_by_performance(perf: Sequence[float], params: Sequence[Sequence[float]]) -> list[list[float]]:
    """The gait of the highest performance after each trial (the first on ties)."""
    out, best = [], -float("inf")
    cur: list[float] = []
    for p, x in zip(perf, params, strict=True):
        if p > best:
            best, cur = p, list(x)
        out.append(cur)
    return out


# ---------------------------------------------------------------- the platform
