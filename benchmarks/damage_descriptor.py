"""Damages against behaviour cells: does each damage of the biped favour gaits of other duty factors?

A quick in-process measurement (no platform processes) for the biped's damage configurations and its behaviour
descriptor (docs/damage.md, robot and descriptor section). It draws ``--gaits`` gaits from a scrambled Sobol
sequence over the gait box (:data:`robots.biped.card.GAIT_BOUNDS`), adds the reference gait
(:data:`robots.biped.gait.REFERENCE_GAIT`), and runs every gait once on the undamaged biped and on each damage
of :data:`DAMAGES` with the workers' own rollout (``workers.sim.rollout.run_rollout``), all from the same
perturbed start (seed ``--seed``: paired starts). Each trial lasts ``--duration`` s.

Per trial: the performance ``-total_cost / duration`` (the walk task's score per second: distance walked plus
one per second survived, less the fall penalty; higher is better) and the descriptor the worker reports
(``result.descriptor``: the duty factor of each foot), filed in a ``--bins`` x ``--bins`` grid over its box
``[0, 1]^2``. Per configuration it reports the best gait, its descriptor and cell, the cells that hold a
gait within 10 % of that configuration's best performance, and how the best gaits of the other configurations
do on it (a cross table: a gait that is best on one robot and poor on another is what a behaviour map's
diversity is for). The best gait of each configuration is re-run from ``--robust-starts`` new starts (seeds
``1000 + i``) for its mean performance, falls and descriptor spread.

The best known gait per configuration: its best sampled gait refined on that robot by a (1 + ``--es-offspring``)
evolution strategy for ``--es-generations`` generations on the mean performance over ``--es-starts`` starts
(seeds ``100 + i``). Every refined gait then runs on every configuration from the ``--robust-starts`` new
starts: mean performance, falls and mean descriptor (``best_known``; its cell is that of the mean descriptor on
its own robot), and per configuration the best of the refined gaits on it (``best_of_pool``: a gait refined on
another robot may do better from new starts than the one refined on a few starts of its own). Load
(``os.getloadavg``) before and after.

    python benchmarks/damage_descriptor.py [--gaits 128] [--duration 6] [--bins 20] [--seed 0] [--es-generations 8]

Prints a summary and writes ``benchmarks/results/damage_descriptor.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import qmc

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import workers.sim.gait  # noqa: E402,F401  (registers the "gait" policy kind)
from benchmarks.provenance import commit  # noqa: E402
from robots.biped.card import DESCRIPTOR_NAMES, GAIT_BOUNDS  # noqa: E402
from robots.biped.gait import REFERENCE_GAIT  # noqa: E402
from schemas.messages import RolloutJob  # noqa: E402
from schemas.robots import BipedConfig  # noqa: E402
from workers.sim.rollout import run_rollout  # noqa: E402

#: The configurations measured: the undamaged biped and the issue's five damages (as robot_variants entries).
DAMAGES: dict[str, dict[str, float]] = {
    "intact": {},
    "left_knee_30pct": {"strength_knee_left": 0.3},
    "right_hip_40pct": {"strength_hip_right": 0.4},
    "left_shank_25pct_shorter": {"shank_length_left": 0.3},
    "right_knee_locked": {"lock_knee_right": 0.2},
    "torso_plus_50pct": {"extra_torso_mass": 2.0},
}


def evaluate(gait: np.ndarray, damage: dict[str, float], duration: float, seed: int) -> tuple[float, list[float], bool]:
    """``(performance, descriptor, fell)`` of one trial of ``gait`` on the biped with ``damage``."""
    job = RolloutJob.model_validate(dict(
        experiment_id="damage-descriptor", trial_index=0, robot=BipedConfig(**damage).model_dump(),
        task=dict(name="walk", duration_s=duration),
        trial=dict(policy=dict(kind="gait", params=[float(v) for v in gait]), seed=seed)))
    traj = run_rollout(job)
    r = traj.result
    assert r is not None and r.descriptor is not None
    return -r.total_cost / duration, list(r.descriptor), r.steps < round(duration / 0.02)


def mean_over_starts(gait: np.ndarray, damage: dict[str, float], duration: float,
                     seeds: list[int]) -> tuple[float, list[float], int]:
    """``(mean performance, mean descriptor, falls)`` of ``gait`` from the starts of ``seeds``."""
    runs = [evaluate(gait, damage, duration, s) for s in seeds]
    return (float(np.mean([p for p, _, _ in runs])), [float(v) for v in np.mean([d for _, d, _ in runs], axis=0)],
            int(sum(f for _, _, f in runs)))


def refine(start: np.ndarray, damage: dict[str, float], duration: float, generations: int, offspring: int,
           seeds: list[int], rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """A (1 + ``offspring``) evolution strategy from ``start`` on the mean performance over ``seeds``' starts.

    Gaussian steps of 0.1 of the gait box per parameter, halved after a generation without improvement and
    clipped to the box; returns the best gait and its mean performance.
    """
    lo, hi = np.array(GAIT_BOUNDS).T
    best, best_perf = start.copy(), mean_over_starts(start, damage, duration, seeds)[0]
    sigma = 0.1
    for _ in range(generations):
        kids = np.clip(best + sigma * (hi - lo) * rng.standard_normal((offspring, len(lo))), lo, hi)
        perfs = [mean_over_starts(k, damage, duration, seeds)[0] for k in kids]
        i = int(np.argmax(perfs))
        if perfs[i] > best_perf:
            best, best_perf = kids[i], perfs[i]
        else:
            sigma /= 2.0
    return best, best_perf


def cell(d: list[float], bins: int) -> tuple[int, int]:
    """The grid cell of a descriptor in ``[0, 1]^2``."""
    return (min(int(d[0] * bins), bins - 1), min(int(d[1] * bins), bins - 1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gaits", type=int, default=128)
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--bins", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--robust-starts", type=int, default=5)
    ap.add_argument("--es-generations", type=int, default=8)
    ap.add_argument("--es-offspring", type=int, default=8)
    ap.add_argument("--es-starts", type=int, default=4)
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "damage_descriptor.json")
    args = ap.parse_args()
    load_before = os.getloadavg()
    started = time.perf_counter()
    lo, hi = np.array(GAIT_BOUNDS).T
    gaits = np.vstack([np.array(REFERENCE_GAIT),
                       qmc.scale(qmc.Sobol(len(GAIT_BOUNDS), seed=args.seed).random(args.gaits), lo, hi)])
    perf = {name: np.empty(len(gaits)) for name in DAMAGES}
    desc = {name: np.empty((len(gaits), 2)) for name in DAMAGES}
    fell = {name: np.empty(len(gaits), dtype=bool) for name in DAMAGES}
    for name, damage in DAMAGES.items():
        for i, g in enumerate(gaits):
            perf[name][i], d, fell[name][i] = evaluate(g, damage, args.duration, args.seed)
            desc[name][i] = d
        print(f"{name}: best {perf[name].max():.3f}, {int((~fell[name]).sum())} of {len(gaits)} up", file=sys.stderr)
    best = {name: int(np.argmax(perf[name])) for name in DAMAGES}
    configs: dict[str, Any] = {}
    for name, damage in DAMAGES.items():
        b = best[name]
        top = perf[name].max()
        near = sorted({cell(list(desc[name][i]), args.bins) for i in range(len(gaits))
                       if perf[name][i] >= top - 0.1 * abs(top)})
        robust = [evaluate(gaits[b], damage, args.duration, 1000 + k) for k in range(args.robust_starts)]
        configs[name] = {
            "damage": damage,
            "best_gait_index": b,
            "best_gait": [round(float(v), 4) for v in gaits[b]],
            "best_performance": round(float(top), 4),
            "best_descriptor": [round(float(v), 4) for v in desc[name][b]],
            "best_cell": list(cell(list(desc[name][b]), args.bins)),
            "cells_within_10pct_of_best": [list(c) for c in near],
            "cells_filled": len({cell(list(d), args.bins) for d in desc[name]}),
            "trials_not_fallen": int((~fell[name]).sum()),
            "reference_gait": {"performance": round(float(perf[name][0]), 4),
                               "descriptor": [round(float(v), 4) for v in desc[name][0]], "fell": bool(fell[name][0])},
            "best_gait_new_starts": {
                "mean_performance": round(float(np.mean([p for p, _, _ in robust])), 4),
                "falls": int(sum(f for _, _, f in robust)),
                "descriptors": [[round(float(v), 4) for v in d] for _, d, _ in robust]},
            "best_gaits_of_the_others_here": {other: round(float(perf[name][best[other]]), 4) for other in DAMAGES},
        }
    # Refine each configuration's best sampled gait on its own robot (the best known gait per damage), then
    # run every refined gait on every configuration from new starts: the cross table of the best known gaits.
    rng = np.random.default_rng(args.seed)
    es_seeds = [100 + k for k in range(args.es_starts)]
    new_seeds = [1000 + k for k in range(args.robust_starts)]
    refined = {name: refine(gaits[best[name]], damage, args.duration, args.es_generations, args.es_offspring,
                            es_seeds, rng)[0] for name, damage in DAMAGES.items()}
    known: dict[str, Any] = {}
    for name, damage in DAMAGES.items():
        cross = {other: mean_over_starts(refined[other], damage, args.duration, new_seeds) for other in DAMAGES}
        perf_here, desc_here, falls_here = cross[name]
        known[name] = {
            "gait": [round(float(v), 4) for v in refined[name]],
            "new_starts_mean_performance": round(perf_here, 4),
            "new_starts_falls": falls_here,
            "new_starts_mean_descriptor": [round(v, 4) for v in desc_here],
            "cell": list(cell(desc_here, args.bins)),
            "gaits_of_each_config_here": {o: {"mean_performance": round(p, 4), "falls": f,
                                              "mean_descriptor": [round(v, 4) for v in d]}
                                          for o, (p, d, f) in cross.items()},
        }
        pick = max(DAMAGES, key=lambda o: cross[o][0])  # the best of the refined gaits on this robot
        known[name]["best_of_pool"] = {"gait_of": pick, "mean_performance": round(cross[pick][0], 4),
                                       "falls": cross[pick][2],
                                       "mean_descriptor": [round(v, 4) for v in cross[pick][1]],
                                       "cell": list(cell(cross[pick][1], args.bins))}
        print(f"{name}: refined {perf_here:.3f} ({falls_here} falls), descriptor {desc_here}", file=sys.stderr)
    shift = {name: round(float(np.mean(np.abs(desc[name] - desc["intact"]).sum(axis=1))), 4)
             for name in DAMAGES if name != "intact"}
    res = {
        "benchmark": "damage_descriptor",
        "commit": commit(ROOT),
        "settings": {"gaits": args.gaits, "duration_s": args.duration, "bins": args.bins, "seed": args.seed,
                     "robust_starts": args.robust_starts, "descriptor": list(DESCRIPTOR_NAMES)},
        "configs": configs,
        "distinct_best_cells": len({tuple(c["best_cell"]) for c in configs.values()}),
        "best_known": known,
        "distinct_best_known_cells": len({tuple(k["cell"]) for k in known.values()}),
        "distinct_best_of_pool_cells": len({tuple(k["best_of_pool"]["cell"]) for k in known.values()}),
        "mean_l1_descriptor_shift_from_intact": shift,
        "wall_s": round(time.perf_counter() - started, 1),
        "loadavg_before": [round(v, 2) for v in load_before],
        "loadavg_after": [round(v, 2) for v in os.getloadavg()],
        "host": {"machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()},
    }
    summary = {n: {k: c[k] for k in ("best_performance", "best_descriptor", "best_cell", "trials_not_fallen")}
               for n, c in configs.items()}
    summary_known = {n: {k: c[k] for k in ("new_starts_mean_performance", "new_starts_falls",
                                           "new_starts_mean_descriptor", "cell", "best_of_pool")}
                     for n, c in known.items()}
    print(json.dumps({"summary": summary, "best_known": summary_known,
                      "distinct_best_cells": res["distinct_best_cells"],
                      "shift": shift, "wall_s": res["wall_s"]}, indent=2))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
