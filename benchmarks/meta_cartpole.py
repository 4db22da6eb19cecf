"""Meta-RL cart-pole benchmark through the real platform (Saemundsson, Hofmann & Deisenroth, UAI 2018).

The reference set-up: cart-pole swing-up with pole mass m and length l, |u| <= 20 N, 3 s trials, measurement
noise 0.01 per state dim, success = the tip within 0.08 m of upright for the last 10 steps, latent dimension
2, MPC horizon 10. Per seed and method (``meta``, ``independent``, ``aggregated``, in the same run):

1. **training**: one experiment over the 6 configurations (m, l) in {0.4, 0.6, 0.8} x {0.6, 0.8}, one trial
   per unsolved configuration per batch until each is solved (or ``--train-trials`` per configuration):
   interaction per configuration until its first success (its random trial included);
2. **unseen**: the 4 configurations (0.7, 0.5), (0.7, 0.7), (0.9, 0.5), (0.9, 0.7). ``meta`` starts from the
   trained model by name (``model: {meta: ...}``: the shared GP fixed, only q(h*) inferred, no random trial);
   ``aggregated`` starts from its trained GP's data (pooled with the new data); ``independent`` starts from
   scratch (one random trial first). Reported: the fraction of (configuration, seed) pairs solved by each
   configuration's trial 1, 2, 3, ..., few-shot inference time, wall clock.

Targets (meta): >= 80 % of the unseen pairs solved in trial 1 and 100 % by trial 2; training interaction per
configuration <= 15 s. The baselines are measured, not targeted. Reference figures: per training task
independent 16.1 s, aggregated 23.7 s, meta 15.1 s.

    python benchmarks/meta_cartpole.py [--seeds 5] [--seed-offset 0] [--methods meta,independent,aggregated]
                                       [--parallel 2] [--train-trials 8] [--unseen-trials 4]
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
from schemas.predictions import LatentPlan  # noqa: E402
from schemas.specs import ExperimentSpec  # noqa: E402
from workers.recording import read_trial_mcap  # noqa: E402

TRAIN = [(m, l) for m in (0.4, 0.6, 0.8) for l in (0.6, 0.8)]
UNSEEN = [(0.7, 0.5), (0.7, 0.7), (0.9, 0.5), (0.9, 0.7)]
ALGORITHM: dict[str, Any] = {"kind": "gpmpc_meta", "horizon": 10, "latent_dim": 2, "inducing_points": 150}
TARGETS = {"meta_unseen_solved_by_trial_1": 0.8, "meta_unseen_solved_by_trial_2": 1.0,
           "meta_training_interaction_s_per_task": 15.0}


def spec_for(method: str, seed: int, configs: list[tuple[float, float]], trials_per: int,
             model: dict[str, str] | None, tag: str) -> ExperimentSpec:
    data: dict[str, Any] = {
        "name": f"bench-meta-{method}-{tag}-{seed}",
        "robot": {"name": "cartpole", "max_force": 20.0, "noise_std": 0.01},
        "robot_variants": [{"pole_mass": m, "pole_length": l} for m, l in configs],
        "task": {"name": "swingup", "duration_s": 3.0, "cost_width": 0.25},
        "algorithm": dict(ALGORITHM, mode=method),
        "budget": {"max_trials": trials_per * len(configs)}, "seed": seed, "max_attempts": 5}
    if model:
        data["model"] = model
    return spec_from_data(data)


def per_config(exp: Any, n_configs: int) -> tuple[list[dict[str, Any]], list[float]]:
    """Per configuration: its trials in order, interaction until the first success; and the latent update times."""
    trials = exp.trials()
    rows: list[dict[str, Any]] = [{"trials": 0, "interaction_s": 0.0, "first_success_trial": None,
                                   "interaction_s_to_success": None} for _ in range(n_configs)]
    latent_ms: list[float] = []
    for t in sorted(trials, key=lambda t: t.index):
        r = t.result
        if r is None:
            continue
        row = rows[t.spec.variant or 0]
        row["trials"] += 1
        row["interaction_s"] = round(row["interaction_s"] + r.interaction_s, 2)
        if r.success and row["first_success_trial"] is None:
            row["first_success_trial"] = row["trials"]
            row["interaction_s_to_success"] = row["interaction_s"]
        if t.spec.policy.kind == "gpmpc":
            info = read_trial_mcap(exp.trial_data(t.index)).trajectory.step_info or []
            latent_ms += [i["latent_ms"] for i in info if "latent_ms" in i]
    return rows, latent_ms


def run_seed(lab: Any, method: str, seed: int, train_trials: int, unseen_trials: int,
             timeout_s: float) -> dict[str, Any]:
    name = f"bench-meta-{method}-{seed}-{int(time.time())}"
    save = {"save_as": name} if method != "independent" else None
    t0 = time.perf_counter()
    train = lab.submit(spec_for(method, seed, TRAIN, train_trials, save, "train"))
    final = train.wait(timeout=timeout_s, poll_s=2.0)
    t_train = time.perf_counter() - t0
    train_rows, _ = per_config(train, len(TRAIN))
    props = train.proposals()
    latents = next((p.predictions.latents.model_dump() for p in reversed(props)
                    if isinstance(p.predictions, LatentPlan)), None)
    use = {"meta": name} if method != "independent" else None
    unseen = lab.submit(spec_for(method, seed, UNSEEN, unseen_trials, use, "unseen"))
    ufinal = unseen.wait(timeout=timeout_s, poll_s=2.0)
    unseen_rows, latent_ms = per_config(unseen, len(UNSEEN))
    inference = [p.diagnostics.get("latent_inference_seconds") for p in unseen.proposals()]
    out = {"seed": seed, "train_state": final.state, "unseen_state": ufinal.state,
           "train_wall_s": round(t_train, 1), "unseen_wall_s": round(time.perf_counter() - t0 - t_train, 1),
           "train": [dict(r, config=list(c)) for r, c in zip(train_rows, TRAIN, strict=True)],
           "unseen": [dict(r, config=list(c)) for r, c in zip(unseen_rows, UNSEEN, strict=True)],
           "few_shot_inference_s": [round(v, 4) for v in inference if v is not None],
           "online_latent_update_ms": sorted(latent_ms), "latent_embeddings": latents}
    print(json.dumps({"method": method, "seed": seed, "train": [r["first_success_trial"] for r in train_rows],
                      "unseen": [r["first_success_trial"] for r in unseen_rows]}), file=sys.stderr, flush=True)
    return out


def summarise(method: str, runs: list[dict[str, Any]], unseen_trials: int) -> dict[str, Any]:
    train = [r for run in runs for r in run["train"]]
    unseen = [r for run in runs for r in run["unseen"]]
    solved_train = [r["interaction_s_to_success"] for r in train if r["interaction_s_to_success"] is not None]
    by_trial = [round(sum(1 for r in unseen if r["first_success_trial"] is not None
                          and r["first_success_trial"] <= k) / max(len(unseen), 1), 3)
                for k in range(1, unseen_trials + 1)]
    inf = sorted(v for run in runs for v in run["few_shot_inference_s"])
    upd = sorted(v for run in runs for v in run["online_latent_update_ms"])
    return {"method": method, "seeds": [r["seed"] for r in runs],
            "training_tasks_solved": f"{len(solved_train)}/{len(train)}",
            "training_interaction_s_per_task_mean": round(statistics.mean(solved_train), 2) if solved_train else None,
            "training_interaction_s_per_task_median": statistics.median(solved_train) if solved_train else None,
            "unseen_pairs": len(unseen), "unseen_solved_by_trial": by_trial,
            "few_shot_inference_s_max": inf[-1] if inf else None,
            "online_latent_update_ms_p50": upd[len(upd) // 2] if upd else None,
            "online_latent_update_ms_max": upd[-1] if upd else None,
            "wall_s": round(sum(r["train_wall_s"] + r["unseen_wall_s"] for r in runs), 1), "per_seed": runs}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--methods", default="meta,independent,aggregated")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--seed-offset", type=int, default=0)
    ap.add_argument("--parallel", type=int, default=2, help="sim workers and learners")
    ap.add_argument("--train-trials", type=int, default=8, help="trials per training configuration at most")
    ap.add_argument("--unseen-trials", type=int, default=4, help="trials per unseen configuration at most")
    ap.add_argument("--timeout", type=float, default=3 * 3600.0, help="per experiment")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "meta_cartpole.json")
    args = ap.parse_args()
    seeds = range(args.seed_offset, args.seed_offset + args.seeds)
    res: dict[str, Any] = json.loads(args.results.read_text()) if args.results.exists() else {}
    res.update({"benchmark": "meta_cartpole", "targets": TARGETS, "settings": {
        "algorithm": ALGORITHM, "train_configs": TRAIN, "unseen_configs": UNSEEN, "max_force": 20.0,
        "trial_s": 3.0, "noise_std": 0.01, "train_trials_per_config": args.train_trials,
        "unseen_trials_per_config": args.unseen_trials,
        "held_out": "seeds 0-4 chose the settings; report seeds 5+ as held out"}})
    tmp = Path(tempfile.mkdtemp(prefix="gplab-meta-bench-"))
    plat = Platform(tmp, "cartpole", workers=args.parallel, learners=args.parallel)
    try:
        lab = plat.connect()
        try:
            plat.wait_for_workers(lab)
            for method in args.methods.split(","):
                load_before = os.getloadavg()[0]
                runs = [run_seed(lab, method, s, args.train_trials, args.unseen_trials, args.timeout) for s in seeds]
                summary = summarise(method, runs, args.unseen_trials)
                summary["load_avg_1min"] = {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)}
                res.setdefault("runs", {})[f"{method}_seeds{seeds.start}-{seeds.stop - 1}"] = summary
                res["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(),
                                  "platform": platform.platform()}
                args.results.parent.mkdir(parents=True, exist_ok=True)
                args.results.write_text(json.dumps(res, indent=2) + "\n")
                print(json.dumps({k: v for k, v in summary.items() if k != "per_seed"}), flush=True)
        finally:
            lab.close()
    finally:
        plat.close()
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
