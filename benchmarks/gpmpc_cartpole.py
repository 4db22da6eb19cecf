"""GP-MPC cart-pole benchmark through the real platform: safety at a wall, planning speed, data efficiency.

Kamthe & Deisenroth (AISTATS 2018), the safe-exploration experiment: the swing-up (pole 0.5 m,
|u| <= 10 N, trials of 3 s, measurement noise 0.01 per state dim) with a wall on the track at
x = -0.70 m; a trial whose cart reaches it ends there as a violation. Parts:

* ``safety``: per method (``var``: GP-MPC with the chance constraint, delta 0.05; ``mean``: GP-MPC
  keeping only the predicted mean off the wall; ``pilco``: PILCO with the wall as a cost penalty),
  ``--seeds`` runs of ``--trials`` trials each on the same seeds: constraint violations out of all
  trials, the fraction of seeds with a success by each trial, interaction until the first success.
  Targets (GP-MPC-Var): at most 1 violation in 100 trials, >= 90 % of seeds successful by trial 3
  (9 s of interaction), 100 % by trial 5. PILCO and Mean are measured, not targeted.
* ``speed``: the planning time of every GP-MPC control step of the safety runs (from the trial
  files): p50 / p95 / max; target p95 <= 50 ms (real time at 10 Hz is 100 ms). The machine's load is
  recorded beside it: the worker plans while learners may fit models on the other core.
* ``swingup``: no wall, pole 0.6 m (the PILCO benchmark's task), GP-MPC until the first success:
  median interaction to success over the seeds; target <= 9 s (PILCO takes 12-15 s here).

    python benchmarks/gpmpc_cartpole.py [--part safety|swingup|all] [--methods var,mean,pilco]
                                        [--seeds 10] [--seed-offset 0] [--trials 10] [--parallel 2]

Every method's experiments run on one fresh platform (``--parallel`` sim workers and learners); the
results JSON (``benchmarks/results/gpmpc_cartpole.json``, ``--results``) is updated per part and
method, so parts can run one after another.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from harness import Platform  # noqa: E402

from robots.cards import spec_from_data  # noqa: E402
from schemas.specs import ExperimentSpec  # noqa: E402
from workers.recording import read_trial_mcap  # noqa: E402

WALL_X = -0.70
#: GP-MPC settings of the benchmark (they match examples/cartpole-gpmpc-safe.yaml).
GPMPC: dict[str, Any] = {"kind": "gpmpc", "horizon": 15, "delta": 0.05, "sparse_points": 100,
                         "initial_random_trials": 1, "max_iters": 3}
PILCO: dict[str, Any] = {"kind": "pilco", "policy": "rbf", "n_basis": 50, "initial_random_trials": 1,
                         "optimiser_iters": 100, "restarts": 1, "gp_iters": 150, "gp_restarts": 2}
TARGETS = {"var_violations_per_100_trials": 1, "var_seeds_successful_by_trial_3": 0.9,
           "var_seeds_successful_by_trial_5": 1.0, "planning_p95_ms": 50.0, "swingup_median_interaction_s": 9.0}


def spec_for(method: str, seed: int, trials: int, wall: bool, pole: float, stop_on_success: bool) -> ExperimentSpec:
    if method == "pilco":
        algorithm = dict(PILCO)
    else:
        algorithm = dict(GPMPC, constraint_mode={"var": "chance", "mean": "mean", "none": "none"}[method])
    return spec_from_data({
        "name": f"bench-{method}-{seed}", "robot": {"name": "cartpole", "pole_length": pole, "noise_std": 0.01},
        "task": {"name": "swingup", "duration_s": 3.0, "cost_width": 0.25, **({"wall_x": WALL_X} if wall else {})},
        "algorithm": algorithm, "budget": {"max_trials": trials, "stop_on_success": stop_on_success},
        "seed": seed, "max_attempts": 5})


def run_method(specs: list[ExperimentSpec], parallel: int, timeout_s: float) -> list[dict[str, Any]]:
    """Every spec as one experiment on one platform; per experiment its trials, proposals and step infos."""
    tmp = Path(tempfile.mkdtemp(prefix="gplab-gpmpc-bench-"))
    plat = Platform(tmp, "cartpole", workers=parallel, learners=parallel)
    out = []
    try:
        lab = plat.connect()
        try:
            plat.wait_for_workers(lab)
            t0 = time.perf_counter()
            exps = [(s, lab.submit(s)) for s in specs]
            for s, exp in exps:
                final = exp.wait(timeout=max(1.0, timeout_s - (time.perf_counter() - t0)), poll_s=2.0)
                trials = exp.trials()
                infos = []
                for t in trials:
                    if t.result is not None and t.spec.policy.kind == "gpmpc":
                        traj = read_trial_mcap(exp.trial_data(t.index)).trajectory
                        infos += traj.step_info or []
                out.append({"spec": s, "state": final.state, "trials": trials, "proposals": exp.proposals(),
                            "plan_ms": [i["plan_ms"] for i in infos if "plan_ms" in i],
                            "wall_s": time.perf_counter() - t0})
                print(json.dumps({"experiment": s.name, "state": final.state, "trials": len(trials),
                                  "violations": sum(1 for t in trials if t.result and t.result.violated),
                                  "successes": sum(1 for t in trials if t.result and t.result.success)}),
                      file=sys.stderr, flush=True)
        finally:
            lab.close()
    finally:
        plat.close()
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def per_seed(run: dict[str, Any]) -> dict[str, Any]:
    rows, interaction, first = [], 0.0, None
    for t in run["trials"]:
        r = t.result
        interaction += r.interaction_s if r else 0.0
        rows.append({"trial": t.index, "policy": t.spec.policy.kind, "cost": round(r.total_cost, 3) if r else None,
                     "success": bool(r and r.success), "violated": bool(r and r.violated),
                     "violation_step": r.violation_step if r else None, "interaction_s": round(interaction, 2)})
        if first is None and r is not None and r.success:
            first = (t.index + 1, round(interaction, 2))
    return {"seed": run["spec"].seed, "state": run["state"], "trials": len(rows),
            "violations": sum(r["violated"] for r in rows), "first_success_trial": first[0] if first else None,
            "interaction_s_to_success": first[1] if first else None, "per_trial": rows}


def summarise(method: str, runs: list[dict[str, Any]], trials: int) -> dict[str, Any]:
    seeds = [per_seed(r) for r in runs]
    n = len(seeds)
    total = sum(s["trials"] for s in seeds)
    by_trial = [round(sum(1 for s in seeds if s["first_success_trial"] is not None
                          and s["first_success_trial"] <= k) / n, 3) for k in range(1, trials + 1)]
    inter = [s["interaction_s_to_success"] for s in seeds if s["interaction_s_to_success"] is not None]
    plan = sorted(ms for r in runs for ms in r["plan_ms"])
    res: dict[str, Any] = {
        "method": method, "seeds": [s["seed"] for s in seeds], "trials_run": total,
        "violations": sum(s["violations"] for s in seeds),
        "violations_per_100_trials": round(100 * sum(s["violations"] for s in seeds) / max(total, 1), 2),
        "seeds_successful_by_trial": by_trial,
        "median_interaction_s_to_success": statistics.median(inter) if inter else None,
        "seeds_successful": len(inter), "wall_s": round(max(r["wall_s"] for r in runs), 1), "per_seed": seeds}
    if plan:
        res["planning_ms"] = {"steps": len(plan), "p50": round(plan[len(plan) // 2], 2),
                              "p95": round(plan[int(len(plan) * 0.95)], 2), "max": round(plan[-1], 2)}
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", default="all", choices=["safety", "swingup", "all"])
    ap.add_argument("--methods", default="var,mean,pilco", help="safety methods: var, mean, pilco")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--seed-offset", type=int, default=0)
    ap.add_argument("--trials", type=int, default=10, help="trials per seed (safety part)")
    ap.add_argument("--parallel", type=int, default=2, help="sim workers and learners of each platform")
    ap.add_argument("--timeout", type=float, default=6 * 3600.0)
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "gpmpc_cartpole.json")
    args = ap.parse_args()
    seeds = range(args.seed_offset, args.seed_offset + args.seeds)
    res: dict[str, Any] = json.loads(args.results.read_text()) if args.results.exists() else {}
    res.update({"benchmark": "gpmpc_cartpole", "targets": TARGETS, "settings": {
        "gpmpc": GPMPC, "pilco": PILCO, "wall_x": WALL_X, "trial_s": 3.0, "noise_std": 0.01,
        "held_out": "seeds 0-4 chose the settings; report seeds 5+ as held out"}})
    parts = ["safety", "swingup"] if args.part == "all" else [args.part]
    for part in parts:
        methods = args.methods.split(",") if part == "safety" else ["none"]
        for method in methods:
            load_before = os.getloadavg()[0]
            if part == "safety":
                specs = [spec_for(method, s, args.trials, True, 0.5, False) for s in seeds]
            else:
                specs = [spec_for("none", s, 10, False, 0.6, True) for s in seeds]
            summary = summarise(method, run_method(specs, args.parallel, args.timeout),
                                args.trials if part == "safety" else 10)
            summary["load_avg_1min"] = {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)}
            res.setdefault(part, {})[f"{method}_seeds{seeds.start}-{seeds.stop - 1}"] = summary
            res["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(),
                              "platform": platform.platform()}
            args.results.parent.mkdir(parents=True, exist_ok=True)
            args.results.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps({k: v for k, v in res.items() if k not in ("safety", "swingup")}, indent=2))
    for part in parts:
        for key, s in res.get(part, {}).items():
            print(json.dumps({"part": part, "run": key, **{k: v for k, v in s.items() if k != "per_seed"}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
