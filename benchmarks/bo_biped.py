"""Gait BO benchmark: robust batch BO against random search on the biped, at an equal budget of starts.

Runs the real platform on loopback: an orchestrator process, ``--workers`` biped sim worker
processes and one learner process. For every seed it submits experiments built from
``examples/biped-bo-gait.yaml``:

* ``bo``: the shipped batch BO with a robust objective: candidates run from up to
  ``starts_per_evaluation`` (``k``) perturbed starts, one trial each, and the GP sees every start as an
  observation (``replicate: every``: each candidate from ``k`` starts; ``survivors``: a new candidate
  from one, and the best candidates that have not fallen yet get more, up to ``k``);
* ``random``: random search over the same box, one start per candidate (``kind: random, policy:
  gait``, the same batch size);
* ``random_starts``: random search with BO's replication settings (only when ``k > 1``), so the
  replicates alone are a baseline too.

The budget (``--budget``, 40) counts every simulated start, for every method; the figures give both
counts (candidates and simulated starts). Every trial is 10 s from a perturbed standing
start; all methods see the same task cost, ``-(distance) - 1 * (seconds survived) + 10 * fell``.

    python benchmarks/bo_biped.py [--seeds 5] [--seed-offset 0] [--budget 40] [--workers 4] [--bo KEY=VALUE]

``--seed-offset K`` runs seeds ``K .. K + N - 1`` (held-out seeds for settings chosen on 0..4); give
it a separate ``--results`` file.

What it reports, per method and seed, from the trials' MCAP files as the orchestrator stored them:

* the best gait: the candidate with the lowest mean total cost over its starts
  (:func:`workers.learner.strategies.observations.best_candidate`, the strategy's own incumbent; with
  one start, the lowest-cost trial), re-evaluated in this process with the workers' rollout code
  (``workers.sim.rollout.run_rollout``) from ``--robust-starts`` (5) new perturbed starts whose seeds
  no experiment used: how many it *walks* from (>= 1 m without falling), its falls and speeds;
* the best walking speed against simulated starts (after ``n`` trials, the highest
  ``distance / duration`` of a trial that did not fall), and the simulated starts until the first
  walking trial;
* both counts: candidates evaluated and simulated starts.

Targets (issue 14, item 7): in >= 8 of 10 held-out seeds the best BO gait walks from >= 4 of the 5
new starts, and BO beats random search at an equal budget of simulated starts: more seeds whose best
gait walks from >= 4 of 5 new starts, and a higher median robust speed (the mean speed over the 5 new
starts with a fall counted as 0), against each random variant. The old figures (every seed finds a
walking trial; median best single-trial speed of BO >= 1.5x random's) are reported beside them.
Machine load (``os.getloadavg``) is sampled through the run. Prints JSON and writes
``benchmarks/results/bo_biped.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from harness import Platform  # noqa: E402

from orchestrator.client.sdk import Experiment  # noqa: E402
from robots.biped.task import SUCCESS_DISTANCE, fallen  # noqa: E402
from robots.cards import load_spec, spec_from_data  # noqa: E402
from schemas.messages import RolloutJob, TrialRecord  # noqa: E402
from schemas.specs import GAIT_PARAMS, ExperimentSpec, GaitPolicySpec, TrialSpec  # noqa: E402
from workers.learner.strategies.observations import best_candidate, collect_observations  # noqa: E402
from workers.recording import read_trial_mcap  # noqa: E402

EXAMPLE = ROOT / "examples" / "biped-bo-gait.yaml"
ROBUST_SEED_BASE = 10_000  # trial seeds of the re-evaluation; the platform's trial seeds are 63-bit hashes
WALKS_NEEDED = 4  # of the 5 new starts


REPLICATION_KEYS = ("starts_per_evaluation", "replicate", "replicate_slots")


def make_specs(seed: int, budget: int, duration: float, overrides: dict[str, Any]) -> dict[str, ExperimentSpec]:
    """The BO experiment of the example (its algorithm updated by ``overrides``) and its random-search
    twins, for one seed; ``random_starts`` copies BO's replication settings."""
    base = load_spec(EXAMPLE).model_dump(mode="json")
    base["budget"] = {"max_trials": budget}
    base["task"]["duration_s"] = duration
    base["seed"] = seed
    alg = dict(base["algorithm"], **overrides)
    rnd = {"kind": "random", "policy": "gait", "bounds": alg["bounds"], "batch_size": alg["batch_size"]}
    specs = {"bo": dict(base, name=f"bench-bo-s{seed}", algorithm=alg),
             "random": dict(base, name=f"bench-random-s{seed}", algorithm=dict(rnd, starts_per_evaluation=1))}
    if alg["starts_per_evaluation"] > 1:
        specs["random_starts"] = dict(base, name=f"bench-random-starts-s{seed}",
                                      algorithm=dict(rnd, **{k: alg[k] for k in REPLICATION_KEYS}))
    return {m: spec_from_data(s) for m, s in specs.items()}


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` pairs (VALUE as JSON, else a string) for the BO algorithm config."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"expected KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def leg_length(spec: ExperimentSpec) -> float:
    return float(spec.robot.thigh_length + spec.robot.shank_length)  # type: ignore[union-attr]


def trial_outcome(exp: Experiment, trial: TrialRecord, spec: ExperimentSpec) -> dict[str, Any]:
    """Distance, fall and speed of one stored trial, from its MCAP file."""
    data = read_trial_mcap(exp.trial_data(trial.index)).trajectory
    distance = float(data.states[-1, 0] - data.states[0, 0])
    fell = bool(np.any(fallen(data.states[1:], leg_length(spec))))
    assert trial.result is not None
    return {"index": trial.index, "seed": trial.spec.seed, "total_cost": trial.result.total_cost,
            "distance_m": round(distance, 4), "fell": fell, "speed_m_s": round(distance / spec.task.duration_s, 4),
            "success": trial.result.success,
            "params": [round(v, 5) for v in trial.spec.policy.params]}  # type: ignore[union-attr]


def robustness(spec: ExperimentSpec, params: list[float], starts: int) -> dict[str, Any]:
    """Re-run one gait from ``starts`` new perturbed starts with the workers' rollout code.

    Returns:
        ``walks`` (starts it walked >= 1 m from without falling), ``falls``, ``fall_rate``, the speeds
        and their mean, and ``robust_speed_m_s``: the mean speed with a start it fell from counted 0.
    """
    import workers.sim.gait  # noqa: F401  (registers the policy kind)
    from workers.sim.rollout import run_rollout

    policy = GaitPolicySpec(params=params)
    speeds, fell = [], []
    for r in range(starts):
        job = RolloutJob(experiment_id="robustness", trial_index=r, robot=spec.robot, task=spec.task,
                         trial=TrialSpec(policy=policy, seed=ROBUST_SEED_BASE + r), record=False)
        traj = run_rollout(job)
        fell.append(bool(np.any(fallen(traj.states[1:], leg_length(spec)))) or traj.result.failure_reason is not None)
        speeds.append(float(traj.states[-1, 0] - traj.states[0, 0]) / spec.task.duration_s)
    walks = sum(1 for v, f in zip(speeds, fell, strict=True) if not f and v * spec.task.duration_s >= SUCCESS_DISTANCE)
    robust = [0.0 if f else max(v, 0.0) for v, f in zip(speeds, fell, strict=True)]
    return {"starts": starts, "walks": walks, "falls": sum(fell), "fall_rate": sum(fell) / starts,
            "speeds_m_s": [round(v, 3) for v in speeds], "mean_speed_m_s": round(float(np.mean(speeds)), 3),
            "robust_speed_m_s": round(float(np.mean(robust)), 4)}


def summarise(exp: Experiment, spec: ExperimentSpec, robust_starts: int) -> dict[str, Any]:
    """One experiment's figures (see the module docstring)."""
    status = exp.status()
    trials = exp.trials()
    done = sorted((t for t in trials if t.state == "done" and t.result is not None), key=lambda t: t.index)
    outcomes = [trial_outcome(exp, t, spec) for t in done]
    walking = [0.0 if o["fell"] else max(o["speed_m_s"], 0.0) for o in outcomes]
    curve = np.maximum.accumulate(walking).tolist() if walking else []
    first = next((n + 1 for n, o in enumerate(outcomes) if o["success"]), None)
    k = getattr(spec.algorithm, "starts_per_evaluation", 1)
    obs = collect_observations(trials, GAIT_PARAMS)
    best = best_candidate(obs, k)
    robust = None if best is None else robustness(spec, best.params, robust_starts)
    by_index = {o["index"]: o for o in outcomes}
    return {
        "experiment_id": exp.id, "state": status.state, "starts_per_evaluation": k,
        "simulated_starts": len(done), "candidates": len({tuple(t.spec.policy.params) for t in done}),  # type: ignore
        "trials_failed": status.trials_failed,
        "best_speed_m_s": round(curve[-1], 4) if curve else 0.0,
        "best_speed_vs_simulated_starts": [round(v, 4) for v in curve],
        "simulated_starts_to_first_walk": first,
        "walking_trials": sum(1 for o in outcomes if o["success"]),
        "fallen_trials": sum(1 for o in outcomes if o["fell"]),
        "best_gait": None if best is None else {
            "trial_indices": best.indices, "mean_cost": round(best.mean_cost, 4), "starts": best.starts,
            "falls_in_search": sum(by_index[i]["fell"] for i in best.indices if i in by_index),
            "params": best.params},
        "best_gait_new_starts": robust,
        "wall_s": None if status.finished_at is None else round(status.finished_at - status.created_at, 1),
        "trials": outcomes,
    }


class LoadSampler:
    """``os.getloadavg()`` every ``period`` s on a daemon thread, for the figures' context."""

    def __init__(self, period: float = 10.0) -> None:
        self.samples: list[tuple[float, float, float]] = [os.getloadavg()]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(period,), daemon=True)
        self._thread.start()

    def _run(self, period: float) -> None:
        while not self._stop.wait(period):
            self.samples.append(os.getloadavg())

    def summary(self) -> dict[str, Any]:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.samples.append(os.getloadavg())
        one = [s[0] for s in self.samples]
        return {"loadavg_start": [round(v, 2) for v in self.samples[0]],
                "loadavg_end": [round(v, 2) for v in self.samples[-1]],
                "load1_mean": round(float(np.mean(one)), 2), "load1_max": round(max(one), 2),
                "samples": len(one), "period_s": 10.0}


def git_commit() -> dict[str, Any]:
    """The checkout's commit and whether tracked files differ from it."""
    def git(*a: str) -> str:
        return subprocess.run(["git", "-C", str(ROOT), *a], capture_output=True, text=True, check=False).stdout.strip()
    return {"commit": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}


def method_figures(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Figures of one method over its seeds."""
    robust = [r["best_gait_new_starts"] for r in runs]
    walks = [0 if x is None else x["walks"] for x in robust]
    speeds = [0.0 if x is None else x["robust_speed_m_s"] for x in robust]
    return {
        "seeds_best_gait_walks_from_ge4_of_5_new_starts": f"{sum(w >= WALKS_NEEDED for w in walks)}/{len(walks)}",
        "n_seeds_walks_ge4_of_5": sum(w >= WALKS_NEEDED for w in walks),
        "best_gait_new_starts_walked": walks,
        "best_gait_fall_rate_on_new_starts": [None if x is None else x["fall_rate"] for x in robust],
        "median_robust_speed_m_s": round(float(statistics.median(speeds)), 4),
        "median_best_single_trial_speed_m_s": round(float(statistics.median(r["best_speed_m_s"] for r in runs)), 4),
        "seeds_with_a_walking_trial": f"{sum(r['simulated_starts_to_first_walk'] is not None for r in runs)}"
                                      f"/{len(runs)}",
        "simulated_starts": [r["simulated_starts"] for r in runs],
        "candidates": [r["candidates"] for r in runs],
        "median_wall_s": (None if any(r["wall_s"] is None for r in runs)
                          else statistics.median(r["wall_s"] for r in runs)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5, help="experiments per method (seeds 0..N-1)")
    ap.add_argument("--seed-offset", type=int, default=0, help="first seed (seeds OFFSET..OFFSET+N-1)")
    ap.add_argument("--budget", type=int, default=40, help="simulated starts (trials) per experiment")
    ap.add_argument("--workers", type=int, default=4, help="biped sim worker processes")
    ap.add_argument("--duration", type=float, default=10.0, help="trial length, s")
    ap.add_argument("--bo", action="append", default=[], metavar="KEY=VALUE",
                    help="override a field of the example's BO config (e.g. starts_per_evaluation=3); "
                         "random_starts copies the replication fields")
    ap.add_argument("--robust-starts", type=int, default=5, help="new perturbed starts to re-evaluate each best gait")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds to wait for all experiments")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "bo_biped.json")
    args = ap.parse_args()
    if args.seeds < 1 or args.seed_offset < 0 or args.budget < 1 or args.workers < 1:
        ap.error("--seeds, --budget and --workers must be positive and --seed-offset non-negative")
    try:
        overrides = parse_overrides(args.bo)
        make_specs(args.seed_offset, args.budget, args.duration, overrides)
    except ValueError as e:
        ap.error(f"--bo: {e}")

    t0 = time.monotonic()
    load = LoadSampler()
    code = git_commit()
    tmp = Path(tempfile.mkdtemp(prefix="gplab-bo-biped-"))
    plat = Platform(tmp, "biped", args.workers)
    runs: dict[str, list[dict[str, Any]]] = {}
    try:
        lab = plat.connect()
        try:
            submitted = []
            for seed in range(args.seed_offset, args.seed_offset + args.seeds):
                for method, spec in make_specs(seed, args.budget, args.duration, overrides).items():
                    submitted.append((method, seed, spec, lab.submit(spec)))
            deadline = time.monotonic() + args.timeout
            for method, seed, spec, exp in submitted:
                exp.wait(timeout=max(1.0, deadline - time.monotonic()))
                run = {"seed": seed, **summarise(exp, spec, args.robust_starts)}
                runs.setdefault(method, []).append(run)
                brief = {k: v for k, v in run.items() if k not in ("trials", "best_speed_vs_simulated_starts")}
                print(json.dumps(brief), file=sys.stderr, flush=True)
        finally:
            lab.close()
    finally:
        plat.close()

    figures = {m: method_figures(r) for m, r in runs.items()}
    bo = figures["bo"]
    versus = {}
    for m in (m for m in figures if m != "bo"):
        f = figures[m]
        more = bo["n_seeds_walks_ge4_of_5"] > f["n_seeds_walks_ge4_of_5"]
        faster = bo["median_robust_speed_m_s"] > f["median_robust_speed_m_s"]
        ratio = (bo["median_best_single_trial_speed_m_s"] / f["median_best_single_trial_speed_m_s"]
                 if f["median_best_single_trial_speed_m_s"] > 0 else None)
        versus[m] = {"more_seeds_walking_ge4_of_5": more, "higher_median_robust_speed": faster,
                     "bo_beats": more and faster,
                     "median_best_single_trial_speed_ratio": None if ratio is None else round(ratio, 3)}
    example = make_specs(args.seed_offset, args.budget, args.duration, overrides)
    n_seeds = len(runs["bo"])
    need = -(-8 * n_seeds // 10)  # >= 8 of 10
    res = {
        "benchmark": "bo_biped",
        "setting": {"seeds": args.seeds, "seed_offset": args.seed_offset, "budget_simulated_starts": args.budget,
                    "workers": args.workers, "duration_s": args.duration,
                    "bo_overrides_of_the_example": overrides,
                    "methods": {m: s.algorithm.model_dump(mode="json", exclude={"bounds"})
                                for m, s in example.items()},
                    "bounds": example["bo"].algorithm.bounds,
                    "robust_starts": args.robust_starts, "robust_start_seeds": [ROBUST_SEED_BASE + r for r in
                                                                                range(args.robust_starts)],
                    "start_perturbation": example["bo"].robot.start_perturbation,  # type: ignore[union-attr]
                    "walk_definition": f">= {SUCCESS_DISTANCE} m without falling (task success)",
                    "best_gait": "lowest mean total cost over a candidate's starts (best_candidate)",
                    "robust_speed": "mean speed over the new starts, a start it fell from counted 0",
                    "worker_command": "python -m workers.sim --robot biped --connect EP"},
        "targets": {
            "bo_seeds_walking_from_ge4_of_5_new_starts": f">= 8 of 10 seeds ({need} of {n_seeds} here)",
            "bo_beats_random_at_equal_simulated_starts": "more such seeds and a higher median robust speed, "
                                                         "against every random variant",
            "old_bo_walks_within_budget": "every seed", "old_median_speed_ratio_bo_over_random": 1.5},
        "measured": {"by_method": figures, "bo_versus": versus},
        "meets_targets": {
            "bo_walks_from_new_starts": bo["n_seeds_walks_ge4_of_5"] >= need,
            "bo_beats_random": bool(versus) and all(v["bo_beats"] for v in versus.values()),
            "old_bo_walks": bo["seeds_with_a_walking_trial"] == f"{n_seeds}/{n_seeds}",
            "old_speed_ratio": all((v["median_best_single_trial_speed_ratio"] or 0) >= 1.5 for v in versus.values()),
        },
        "runs": runs,
        "wall_s": round(time.monotonic() - t0, 1),
        "code": code,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
                    "load": load.summary()},
    }
    print(json.dumps({k: v for k, v in res.items() if k != "runs"}, indent=2))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
