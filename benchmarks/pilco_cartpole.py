"""PILCO cart-pole swing-up benchmark: data efficiency, wall-clock and calibration through the platform.

Per seed it starts a real orchestrator, one cart-pole worker and one learner on a free loopback port,
submits the swing-up (pole 0.6 m, dt 0.1 s, trials of 3 s, mu0 hanging at rest, Sigma0 = 0.1^2 I, cost
width 0.25 m, measurement noise 0.01 std on every state dimension as in pilco-matlab, one random trial
first, one trial past the first success, then cancelled) and reports:

* the trials and seconds of interaction until the first success (success: the pole tip within 0.08 m
  of the upright tip for the last 10 control steps of a trial), and until the task is **solved**: a
  successful trial whose policy also succeeds from at least 18 of 20 fresh starts drawn from p(x0)
  (simulated, not counted as interaction);
* the wall-clock time of every learning iteration (the learner's time per learn job) and of the whole
  run (submission to the experiment's end);
* the calibration: the fraction of the real states (read back from each trial's MCAP file) that lie
  inside the predicted mean +- 2 sigma of the proposal that produced the trial.

    python benchmarks/pilco_cartpole.py --seeds 10 [--seed-offset 0] [--duration 3.0] [--noise 0.01]

Prints JSON and writes ``benchmarks/results/pilco_cartpole.json``. Targets: every seed solved within 30 s
of interaction, median interaction until solved <= 15 s; <= 90 s per seed (the earlier targets, first
success of at least 9 of 10 seeds within 30 s and <= 5 min per seed, are reported beside them).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pilco_common import EVAL_NEEDED, EVAL_STARTS, add_arguments, overrides, run_seeds, write_results  # noqa: E402

from robots.cards import spec_from_data  # noqa: E402
from schemas.specs import ExperimentSpec  # noqa: E402

INTERACTION_LIMIT_S = 30.0
TARGETS = {"seeds_solved_within_30s": "all (100 %)", "median_interaction_to_solved_s": 15.0,
           "wall_clock_per_seed_s": 90.0, "earlier": {"seeds_succeeding_within_30s": "at least 9 of 10 (90 %)",
                                                     "median_interaction_to_success_s": 15.0,
                                                     "wall_clock_per_seed_s": 300.0}}
#: The strategy settings the benchmark runs (they match examples/cartpole-pilco-swingup.yaml). The fresh-start
#: screen and the stall rule are off: measured on seeds 0-4 they were slower to solve (median 18 s against 15 s,
#: results/pilco_cartpole_restarts.json); rerun them with --set fresh_starts=3 --set screen_iters=10
#: --set stall_trials=1 --set stall_rel_tol=0.05.
ALGORITHM: dict[str, Any] = {"kind": "pilco", "policy": "rbf", "n_basis": 50, "initial_random_trials": 1,
                             "optimiser_iters": 100, "restarts": 1, "gp_iters": 150, "gp_restarts": 2,
                             "cost_width": 0.25}


def make_spec(seed: int, duration_s: float, algorithm: dict[str, Any], noise: float) -> ExperimentSpec:
    return spec_from_data({
        "name": f"bench-pilco-{seed}",
        "robot": {"name": "cartpole", "pole_length": 0.6, "dt": 0.1, "noise_std": noise},
        "task": {"name": "swingup", "duration_s": duration_s, "cost_width": 0.25},
        "algorithm": algorithm,
        "budget": {"max_trials": math.floor(INTERACTION_LIMIT_S / duration_s + 1e-9)},
        "seed": seed,
    })


def summary(seeds: list[dict[str, Any]], duration_s: float) -> dict[str, Any]:
    n = len(seeds)
    ok = [s for s in seeds if s["success_within_30s"]]
    inter = sorted(s["interaction_s_to_success"] if s["success"] else math.inf for s in seeds)
    median = statistics.median(inter) if inter else math.inf
    solved = [s for s in seeds if s["solved_within_30s"]]
    inter_solved = sorted(s["interaction_s_to_solved"] if s["solved"] else math.inf for s in seeds)
    median_solved = statistics.median(inter_solved) if inter_solved else math.inf
    trials = sorted(s["trials_to_success"] if s["success"] else math.inf for s in seeds)
    median_trials = statistics.median(trials) if trials else math.inf
    walls = [s["wall_s"] for s in seeds]
    calib = [s["calibration_2sigma"] for s in seeds if s["calibration_2sigma"] is not None]
    frac = len(ok) / n if n else 0.0
    return {
        "seeds": n,
        "seeds_solved_within_30s": len(solved),
        "median_interaction_s_to_solved": median_solved if math.isfinite(median_solved) else None,
        "seeds_succeeding_within_30s": len(ok),
        "fraction_succeeding_within_30s": round(frac, 3),
        "median_interaction_s_to_success": median if math.isfinite(median) else None,
        "median_trials_to_success": median_trials if math.isfinite(median_trials) else None,
        "note": "a seed without success counts as infinitely many trials/seconds in the medians",
        "max_wall_s_per_seed": max(walls) if walls else None,
        "median_wall_s_per_seed": statistics.median(walls) if walls else None,
        "mean_calibration_2sigma": round(float(np.mean(calib)), 3) if calib else None,
        "meets": {
            "solved_within_30s": bool(seeds) and len(solved) == n,
            "median_interaction_to_solved": math.isfinite(median_solved) and median_solved <= 15.0,
            "wall_clock_per_seed_90s": bool(walls) and max(walls) <= 90.0,
            "success_within_30s": frac >= 0.9,
            "median_interaction_to_success": math.isfinite(median) and median <= 15.0,
            "wall_clock_per_seed": bool(walls) and max(walls) <= 300.0,
        },
        "trial_length_s": duration_s,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=3.0, choices=[3.0, 4.0], help="trial length (s)")
    add_arguments(ap, ROOT / "benchmarks" / "results" / "pilco_cartpole.json", seeds=10, timeout_s=900.0)
    args = ap.parse_args()
    algorithm = ALGORITHM | overrides(args.set)

    def within_limit(res: dict[str, Any]) -> None:
        res["success_within_30s"] = res["success"] and res["interaction_s_to_success"] <= INTERACTION_LIMIT_S + 1e-9
        res["solved_within_30s"] = res["solved"] and res["interaction_s_to_solved"] <= INTERACTION_LIMIT_S + 1e-9

    seeds = run_seeds(args, lambda seed: make_spec(seed, args.duration, algorithm, args.noise), within_limit)
    res = {
        "benchmark": "pilco_cartpole",
        "settings": {"robot": "cartpole", "pole_length_m": 0.6, "dt_s": 0.1, "trial_length_s": args.duration,
                     "mu0": [0.0, 0.0, 0.0, 0.0], "sigma0": "0.1^2 I", "cost_width_m": 0.25,
                     "measurement_noise_std": args.noise, "trials_past_first_success": args.extra_trials,
                     "solved": f"a successful trial whose policy succeeds from >= {EVAL_NEEDED} of {EVAL_STARTS} "
                     "fresh starts drawn from p(x0) (simulated, not counted as interaction)",
                     "initial_random_trials": algorithm.get("initial_random_trials", 1),
                     "success": "tip within 0.08 m of the upright tip for the last 10 control steps",
                     "max_trials": math.floor(INTERACTION_LIMIT_S / args.duration + 1e-9),
                     "algorithm": algorithm, "processes": "orchestrator + 1 cart-pole worker + 1 learner (1 torch "
                     "thread) on loopback, started fresh per seed; wall_s from submission to the experiment's end",
                     "seeds_run_at_once": args.jobs},
        "summary": summary(seeds, args.duration),
        "targets": TARGETS,
        "per_seed": seeds,
    }
    write_results(res, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
