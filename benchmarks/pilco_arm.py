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

The sparse path (``--sparse``, results in ``benchmarks/results/pilco_arm_sparse.json``): every seed runs
all 8 trials (no stop at success), so the GPs that propose trials 7 and 8 have ``n = 360, 420 >
sparse_threshold`` (300) points and are FITC GPs, hyperparameters fitted on a 300-point subset, then the pseudo-inputs
moved by ``inducing_iters`` L-BFGS iterations (``--set inducing_iters=0``: k-means centres only). It
reports per learning iteration ``n``, whether sparse, the seconds of the GP fit (hyperparameters,
pseudo-inputs) and of the policy optimisation, the FITC NLML before/after, success per trial, and the
fraction of the trials proposed from a sparse model that succeed.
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

from robots.cards import load_spec  # noqa: E402
from schemas.specs import ExperimentSpec  # noqa: E402

SPEC_FILE = ROOT / "examples" / "arm-pilco-reach.yaml"
TRIAL_LIMIT = 8
TARGETS = {"seeds_succeeding_within_8_trials": "at least 4 of 5 (80 %)"}
SPARSE_RESULTS = ROOT / "benchmarks" / "results" / "pilco_arm_sparse.json"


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


def _median(values: list[float | None]) -> float | None:
    got = [v for v in values if v is not None]
    return round(statistics.median(got), 2) if got else None


def sparse_summary(seeds: list[dict[str, Any]], threshold: int) -> dict[str, Any]:
    """The sparse path's figures: per seed the trials that succeeded and ``n`` at the last learning iteration;
    over the seeds the success of the trials proposed from a FITC model, and median seconds per iteration."""
    rows = [r for s in seeds for r in s["per_trial"] if r["gp_sparse"]]
    its = [i for s in seeds for i in s["iterations"] if i["n_points"] is not None]
    sparse_its, exact_its = [i for i in its if i["gp_sparse"]], [i for i in its if not i["gp_sparse"]]
    wins = sum(r["success"] for r in rows)
    return {
        "sparse_threshold": threshold,
        "per_seed": [{"seed": s["seed"], "trials": s["trials"],
                      "trials_succeeded": [r["trial"] + 1 for r in s["per_trial"] if r["success"]],
                      "n_last_iteration": max((i["n_points"] for i in s["iterations"] if i["n_points"]), default=None),
                      "sparse_iterations": sum(i["gp_sparse"] for i in s["iterations"])} for s in seeds],
        "trials_from_sparse_model": len(rows),
        "trials_from_sparse_model_succeeding": wins,
        "fraction_from_sparse_model_succeeding": round(wins / len(rows), 3) if rows else None,
        "median_s_per_iteration": {
            kind: {"gp_hyp_s": _median([i["gp_hyp_s"] for i in group]),
                   "gp_inducing_s": _median([i["gp_inducing_s"] for i in group]),
                   "gp_s": _median([i["gp_s"] for i in group]), "opt_s": _median([i["opt_s"] for i in group]),
                   "iterations": len(group)}
            for kind, group in (("exact", exact_its), ("sparse", sparse_its))},
        "fitc_nlml_drop": [round(i["fitc_nlml_before"] - i["fitc_nlml_after"], 2) for i in sparse_its
                           if i["fitc_nlml_before"] is not None and i["fitc_nlml_after"] is not None],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(ap, ROOT / "benchmarks" / "results" / "pilco_arm.json", seeds=5, timeout_s=1800.0)
    ap.add_argument("--sparse", action="store_true",
                    help="run all 8 trials of every seed (no stop at success) so that the FITC GP proposes the "
                    "7th and 8th; results to benchmarks/results/pilco_arm_sparse.json unless --results is given")
    args = ap.parse_args()
    if args.sparse:
        args.extra_trials = None
        if args.results == ROOT / "benchmarks" / "results" / "pilco_arm.json":
            args.results = SPARSE_RESULTS
        if args.timeout == 1800.0:
            args.timeout = 3600.0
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
                     "sparse": args.sparse,
                     "processes": "orchestrator + 1 arm worker + 1 learner on loopback, started fresh per seed; "
                     "wall_s from submission to the experiment's end"},
        "summary": summary(seeds),
        **({"sparse_summary": sparse_summary(seeds, spec.algorithm.sparse_threshold)} if args.sparse else {}),
        "targets": TARGETS,
        "per_seed": seeds,
    }
    write_results(res, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
