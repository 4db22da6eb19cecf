"""PILCO two-link arm reaching benchmark: trials, interaction and wall clock until success, through the platform.

Per seed it starts a real orchestrator, one arm worker and one learner on a free loopback port and
submits ``examples/arm-pilco-reach.yaml`` with the seed replaced and the budget set to
:data:`TRIAL_LIMIT` trials (stop on success): the planar arm (links 0.5 m and 1 kg each, |tau| <= 2 N m,
dt 0.05 s, trials of 3 s) starts stretched at rest (``Sigma0 = 0.05^2 I``) and must bring its hand to
(0.6, 0.4) m, cost ``1 - exp(-d^2 / (2 * 0.25^2))`` on the hand's distance ``d``, one random trial first.
Success: the hand within 2 cm of the target over the last 0.5 s of a trial. It reports per seed the
trials and seconds of interaction until the first success, the wall clock of every learning iteration
and of the run, and the calibration of the predictions (fraction of real states within the predicted
mean +- 2 sigma).

    python benchmarks/pilco_arm.py --seeds 5 [--seed-offset 0]

Prints JSON and writes ``benchmarks/results/pilco_arm.json``. Target: at least 4 of 5 seeds succeed
within 8 trials.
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

from pilco_common import add_arguments, overrides, run_seeds, write_results  # noqa: E402

from schemas.specs import ExperimentSpec, load_spec  # noqa: E402

SPEC_FILE = ROOT / "examples" / "arm-pilco-reach.yaml"
TRIAL_LIMIT = 8
TARGETS = {"seeds_succeeding_within_8_trials": "at least 4 of 5 (80 %)"}


def make_spec(seed: int, overrides: dict[str, Any], noise: float) -> ExperimentSpec:
    """The example spec with ``seed``, measurement noise ``noise``, a budget of :data:`TRIAL_LIMIT` trials (the
    benchmark cancels it one trial past the first success) and algorithm overrides."""
    base = load_spec(SPEC_FILE)
    return base.model_copy(update={
        "name": f"bench-pilco-arm-{seed}",
        "seed": seed,
        "robot": base.robot.model_copy(update={"noise_std": noise}),
        "budget": base.budget.model_copy(update={"max_trials": TRIAL_LIMIT, "stop_on_success": False}),
        "algorithm": base.algorithm.model_validate(base.algorithm.model_dump() | overrides),
    })


def summary(seeds: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(seeds)
    ok = [s for s in seeds if s["success"] and s["trials_to_success"] <= TRIAL_LIMIT]
    trials = sorted(s["trials_to_success"] if s["success"] else math.inf for s in seeds)
    inter = sorted(s["interaction_s_to_success"] if s["success"] else math.inf for s in seeds)
    walls = [s["wall_s"] for s in seeds]
    calib = [s["calibration_2sigma"] for s in seeds if s["calibration_2sigma"] is not None]
    med_t, med_i = (statistics.median(trials), statistics.median(inter)) if seeds else (math.inf, math.inf)
    frac = len(ok) / n if n else 0.0
    solved = [s for s in seeds if s["solved"] and s["trials_to_solved"] <= TRIAL_LIMIT]
    return {
        "seeds": n,
        "seeds_solved_within_8_trials": len(solved),
        "trials_to_solved": [s["trials_to_solved"] for s in seeds],
        "seeds_succeeding_within_8_trials": len(ok),
        "fraction_succeeding_within_8_trials": round(frac, 3),
        "median_trials_to_success": med_t if math.isfinite(med_t) else None,
        "median_interaction_s_to_success": med_i if math.isfinite(med_i) else None,
        "note": "a seed without success counts as infinitely many trials/seconds in the medians",
        "median_wall_s_per_seed": statistics.median(walls) if walls else None,
        "max_wall_s_per_seed": max(walls) if walls else None,
        "mean_calibration_2sigma": round(float(np.mean(calib)), 3) if calib else None,
        "meets": {"success_within_8_trials": frac >= 0.8},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(ap, ROOT / "benchmarks" / "results" / "pilco_arm.json", seeds=5, timeout_s=1800.0)
    args = ap.parse_args()
    changes = overrides(args.set)
    seeds = run_seeds(args, lambda seed: make_spec(seed, changes, args.noise))
    spec = make_spec(args.seed_offset, changes, args.noise)
    res = {
        "benchmark": "pilco_arm",
        "settings": {"spec_file": str(SPEC_FILE.relative_to(ROOT)), "robot": spec.robot.model_dump(),
                     "task": spec.task.model_dump(), "algorithm": spec.algorithm.model_dump(),
                     "max_trials": TRIAL_LIMIT, "mu0": [0.0, 0.0, 0.0, 0.0], "sigma0": "0.05^2 I",
                     "success": "hand within 0.02 m of the target over the last 0.5 s of a trial",
                     "solved": "a successful trial whose policy succeeds from >= 18 of 20 fresh starts",
                     "measurement_noise_std": args.noise, "trials_past_first_success": args.extra_trials,
                     "processes": "orchestrator + 1 arm worker + 1 learner on loopback, started fresh per seed; "
                     "wall_s from submission to the experiment's end"},
        "summary": summary(seeds),
        "targets": TARGETS,
        "per_seed": seeds,
    }
    write_results(res, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
