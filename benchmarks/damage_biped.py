"""Damage recovery benchmark: a MAP-Elites map of biped gaits built through the lab, and Intelligent Trial and
Error (ITE) adapting five damaged bipeds from it, against three baselines at the same budget (issue 26 part 4).

Runs the real platform on loopback (:class:`harness.Platform`: an orchestrator, ``--workers`` biped sim worker
processes, ``--learners`` learner processes). Per map seed (``--seeds`` maps from ``--seed-offset``; seed 0
chose the settings):

1. **Map.** One ``map_elites`` experiment (``examples/biped-map-elites.yaml`` with ``--map-trials`` trials and
   the map seed) registered with ``model: {save_as: NAME}``. Reported from its proposals' diagnostics: filled
   niches and QD-score against evaluations; from the final artifact (checked by ``archive_from_bytes``): filled
   niches, QD-score, the best gait. Evaluations per second through the lab (done trials over the time from
   submit to the experiment's end) against the raw simulation rate of the same number of workers: the same
   gaits from the same trial seeds run directly with the workers' rollout code (``run_rollout``, no platform,
   no trial file) in ``--workers`` processes; the first ``--raw-trials`` of the map's trials (all by default).
   The sim workers' busy fraction: the fraction of 1 s samples of ``lab.workers()`` in which each was busy,
   and its CPU time over the build's wall time.
2. **Adaptation.** Per damage of :data:`DAMAGES` (``--damages``) and adaptation seed (``--adapt-seeds`` from
   ``--adapt-seed-offset``), with a budget of ``--budget`` (20) trials on the damaged robot:

   * ``ite``: the ``ite`` strategy with ``model: {meta: NAME}`` (its own stopping rule may end it earlier);
   * ``bo``: BO from scratch (``examples/biped-bo-gait.yaml``: qLogNEI with the survival constraint,
     candidates judged on up to 4 starts) on the gait policy of the damaged robot;
   * ``random_niches``: gaits of distinct filled niches of the map drawn uniformly, one trial each, simulated
     in this process with the workers' rollout code (no strategy runs a list of given gaits);
   * ``undamaged_best``: the undamaged robot's best map gait as it is (no trial).

   The undamaged robot's best map gait (:func:`reference_gait`): of the 10 niches of highest performance in the
   map (one trial each), the one of highest robust speed on the intact robot from 5 starts of its own; its
   speed for the ratios is its robust speed on the intact robot from each adaptation seed's fresh starts.

   Recovery is judged on fresh starts: after each trial the method's best gait so far (``ite`` and
   ``random_niches``: the trial of highest performance; ``bo``: its incumbent,
   :func:`~workers.learner.strategies.observations.best_candidate`) runs in this process from the 5 perturbed
   starts of that seed (trial seeds :func:`eval_seeds`, used by no trial of any method); it *recovers* at the
   first trial count whose best gait walks (the walk task's success: >= 1 m without falling) from >= 4 of
   them. Only the trials of the method count as trials. Its speed: the mean speed over the 5 starts with a
   fall counted 0, relative to the undamaged robot's best map gait from the same starts.

Targets (never loosened): map >= 300 filled niches, built in <= 60 min on this 2-core machine, lab rate >= 80 %
of the raw rate; ITE recovers within 10 trials in >= 9 of 10 seeds on every damage, median <= 5 trials (a seed
that does not recover counts as never), recovered speed >= 70 % of the undamaged best (median over the
recovered pairs of each damage). The baselines are measured beside it. Load (``os.getloadavg``) is sampled
through the run; the machine is shared.

    python benchmarks/damage_biped.py [--map-trials 10000] [--adapt-seeds 10] [--damages all]
                                      [--seeds 1] [--seed-offset 0] [--results FILE]

Prints JSON and writes ``benchmarks/results/damage_biped.json`` (after every damage, ``complete`` false until
the end).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.damage_metrics import (  # noqa: E402
    NEW_STARTS,
    TARGETS,
    WALKS_NEEDED,
    best_by_performance,
    eval_seeds,
    ite_targets,
    map_curve,
    method_figures,
    trials_to_recover,
    walk_check,
)
from benchmarks.damage_samplers import BusySampler, LoadSampler, cpu_seconds  # noqa: E402
from benchmarks.harness import Platform  # noqa: E402
from benchmarks.provenance import commit  # noqa: E402
from robots.cards import load_spec, spec_from_data  # noqa: E402
from schemas.endpoints import MODEL_DATA  # noqa: E402
from schemas.messages import ModelDataRequest, RolloutJob, TrialRecord  # noqa: E402
from schemas.specs import GAIT_PARAMS, ExperimentSpec  # noqa: E402

#: The issue's five damages, as fields of the biped's config (docs/damage.md).
DAMAGES: dict[str, dict[str, float]] = {
    "left_knee_30pct": {"strength_knee_left": 0.3},
    "right_hip_40pct": {"strength_hip_right": 0.4},
    "left_shank_25pct_shorter": {"shank_length_left": 0.3},
    "right_knee_locked": {"lock_knee_right": 0.2},
    "torso_plus_50pct": {"extra_torso_mass": 2.0},
}
METHODS = ("ite", "bo", "random_niches", "undamaged_best")
MAP_EXAMPLE = ROOT / "examples" / "biped-map-elites.yaml"
ITE_EXAMPLE = ROOT / "examples" / "biped-ite-weak-knee.yaml"
BO_EXAMPLE = ROOT / "examples" / "biped-bo-gait.yaml"
RANDOM_SEED_BASE = 30_000
REFERENCE_SEED_BASE = 40_000
REFERENCE_CANDIDATES = 10


def _job(robot: dict[str, Any], duration: float, params: Sequence[float], seed: int) -> RolloutJob:
    return RolloutJob.model_validate(dict(
        experiment_id="damage-biped", trial_index=0, robot=robot, task=dict(name="walk", duration_s=duration),
        trial=dict(policy=dict(kind="gait", params=[float(v) for v in params]), seed=seed), record=False))


def simulate(robot: dict[str, Any], duration: float, params: Sequence[float], seed: int) -> dict[str, Any]:
    """One trial with the workers' rollout code: walked (the task's success), speed, performance per second."""
    import workers.sim.gait  # noqa: F401  (registers the "gait" policy kind)
    from workers.sim.rollout import run_rollout

    traj = run_rollout(_job(robot, duration, params, seed))
    r = traj.result
    assert r is not None
    return {"walked": bool(r.success), "speed_m_s": float(traj.states[-1, 0] - traj.states[0, 0]) / duration,
            "performance": -r.total_cost / duration, "steps": r.steps}


def _raw_chunk(args: tuple[list[tuple[list[float], int]], float]) -> int:
    chunk, duration = args
    robot = {"name": "biped"}
    for params, seed in chunk:
        simulate(robot, duration, params, seed)
    return len(chunk)


def raw_rate(gaits: list[tuple[list[float], int]], workers: int, duration: float) -> dict[str, Any]:
    """The same trials (gait, trial seed) directly in ``workers`` processes: trials per second."""
    chunks = [gaits[k::workers] for k in range(workers)]
    ctx = multiprocessing.get_context("spawn")
    load = os.getloadavg()
    with ctx.Pool(workers) as pool:
        pool.map(_raw_chunk, [([], duration)] * workers)  # start-up and imports are not counted
        t0 = time.perf_counter()
        done = sum(pool.map(_raw_chunk, [(c, duration) for c in chunks]))
        wall = time.perf_counter() - t0
    return {"trials": done, "wall_s": round(wall, 2), "trials_per_s": round(done / wall, 3),
            "loadavg_before": [round(v, 2) for v in load], "loadavg_after": [round(v, 2) for v in os.getloadavg()]}


class Checker:
    """Fresh-start checks of gaits on one robot, cached by gait (a best-so-far gait is checked once)."""

    def __init__(self, robot: dict[str, Any], duration: float, seeds: list[int]) -> None:
        self.robot, self.duration, self.seeds = robot, duration, seeds
        self.cache: dict[tuple[float, ...], dict[str, Any]] = {}
        self.simulated = 0

    def check(self, params: Sequence[float]) -> dict[str, Any]:
        key = tuple(float(v) for v in params)
        if key not in self.cache:
            runs = [simulate(self.robot, self.duration, key, s) for s in self.seeds]
            self.simulated += len(runs)
            self.cache[key] = walk_check([(r["walked"], r["speed_m_s"]) for r in runs])
        return self.cache[key]


def recovery(checker: Checker, best_after: Sequence[Sequence[float] | None]) -> dict[str, Any]:
    """Check the best gait after each trial (``best_after[n-1]`` after ``n`` trials) until one recovers."""
    checks: list[dict[str, Any]] = []
    last: tuple[float, ...] | None = None
    for n, params in enumerate(best_after, start=1):
        if params is None:
            continue
        key = tuple(params)
        if key == last:
            continue
        last = key
        c = checker.check(params)
        checks.append({"trials": n, **c, "params": [round(v, 5) for v in params]})
        if c["recovered"]:
            break
    t, speed = trials_to_recover(checks)
    return {"trials": len(best_after), "trials_to_recover": t, "recovered_speed_m_s": speed, "checks": checks}


def best_elite(archive: Any) -> tuple[int, np.ndarray, np.ndarray, float]:
    """The map's best niche: ``(index, params, descriptor, performance)``."""
    idx, params, desc, perf = archive.elites()
    row = int(np.flatnonzero(idx == archive.best())[0])
    return int(idx[row]), params[row], desc[row], float(perf[row])


def done_trials(exp: Any) -> list[TrialRecord]:
    return sorted((t for t in exp.trials() if t.state == "done" and t.result is not None), key=lambda t: t.index)


def build_map(lab: Any, plat: Platform, seed: int, n_trials: int, workers: int, raw_trials: int | None,
              timeout: float) -> tuple[dict[str, Any], str, Any]:
    """Part 1: the map experiment, its figures, the registered name and the final archive."""
    from workers.model_artifacts import archive_from_bytes

    name = f"bench-damage-map-s{seed}-{int(time.time())}"
    data = load_spec(MAP_EXAMPLE).model_dump(mode="json")
    data.update(name=name, seed=seed, budget={"max_trials": n_trials}, model={"save_as": name})
    spec = spec_from_data(data)
    pids = {f"bench-biped-{k}": p.pid for k, p in enumerate(plat.procs[-workers:])}
    cpu0 = {k: cpu_seconds(p) for k, p in pids.items()}
    load0 = os.getloadavg()
    sampler = BusySampler(lab)
    t0 = time.perf_counter()
    exp = lab.submit(spec)
    final = exp.wait(timeout=timeout, poll_s=2.0)
    wall = time.perf_counter() - t0
    busy = sampler.stop()
    cpu = {k: round((cpu_seconds(p) - cpu0[k]) / wall, 4) for k, p in pids.items()}
    load1 = os.getloadavg()
    trials = done_trials(exp)
    props = exp.proposals()
    ref = lab.models(name)[0].ref()  # the registered map, as ite's learn jobs fetch it
    archive = archive_from_bytes(lab.client.call(MODEL_DATA, ModelDataRequest(experiment_id=ref.experiment_id,
                                                                               iteration=ref.iteration)), ref)
    best = best_elite(archive)
    gaits = [([float(v) for v in t.spec.policy.params], int(t.spec.seed)) for t in trials]  # type: ignore[union-attr,arg-type]
    raw = raw_rate(gaits[: raw_trials or len(gaits)], workers, spec.task.duration_s)
    lab_rate = len(trials) / wall
    figures = {
        "experiment_id": exp.id, "state": final.state, "name": name, "seed": seed, "budget_trials": n_trials,
        "trials_done": len(trials), "trials_failed": final.trials_failed, "build_wall_s": round(wall, 1),
        "build_minutes": round(wall / 60, 2), "filled_niches": len(archive), "niches": archive.niches,
        "qd_score": round(float(archive.qd_score(spec.algorithm.qd_offset)), 3),  # type: ignore[union-attr]
        "best_niche": int(best[0]), "best_performance": round(float(best[3]), 4),
        "best_descriptor": [round(float(v), 4) for v in best[2]], "best_params": [float(v) for v in best[1]],
        "curve": map_curve([p.diagnostics for p in props]),
        "lab_trials_per_s": round(lab_rate, 3), "raw": raw,
        "lab_over_raw": round(lab_rate / raw["trials_per_s"], 4),
        "raw_note": "the same gaits and trial seeds as the map's trials (the first raw.trials of them)",
        "worker_busy_fraction": busy, "worker_cpu_fraction": cpu, "busy_samples": len(sampler.samples),
        "loadavg_before": [round(v, 2) for v in load0], "loadavg_after": [round(v, 2) for v in load1],
        "settings": spec.algorithm.model_dump(mode="json", exclude={"bounds"}), "duration_s": spec.task.duration_s,
    }
    return figures, name, archive


def reference_gait(archive: Any, duration: float) -> dict[str, Any]:
    """The undamaged robot's best map gait: of the ``REFERENCE_CANDIDATES`` niches of highest performance (one
    trial each in the map), the one of highest robust speed on the intact robot from 5 starts of its own
    (seeds ``REFERENCE_SEED_BASE + k``, used by no other run)."""
    idx, params, desc, perf = archive.elites()
    top = np.argsort(-perf, kind="stable")[:REFERENCE_CANDIDATES]
    seeds = [REFERENCE_SEED_BASE + k for k in range(NEW_STARTS)]
    checker = Checker({"name": "biped"}, duration, seeds)
    cand = [{"niche": int(idx[r]), "map_performance": round(float(perf[r]), 4),
             "descriptor": [round(float(v), 4) for v in desc[r]], **checker.check(params[r]),
             "params": [float(v) for v in params[r]]} for r in top]
    best = max(cand, key=lambda c: (c["robust_speed_m_s"], c["walks"]))  # the first on ties: the higher in the map
    return {**best, "candidates": [{k: v for k, v in c.items() if k != "params"} for c in cand],
            "reference_seeds": seeds}


def adapt_specs(damage: dict[str, float], seed: int, budget: int, duration: float, map_name: str
                ) -> dict[str, ExperimentSpec]:
    """The ``ite`` and ``bo`` experiments of one damage and adaptation seed."""
    robot = {"name": "biped", **damage}
    ite = load_spec(ITE_EXAMPLE).model_dump(mode="json")
    ite.update(name=f"bench-ite-s{seed}", robot=robot, seed=seed, budget={"max_trials": budget},
               model={"meta": map_name})
    ite["algorithm"]["max_trials"] = budget
    ite["task"]["duration_s"] = duration
    bo = load_spec(BO_EXAMPLE).model_dump(mode="json")
    bo.update(name=f"bench-bo-s{seed}", robot=dict(bo["robot"], **damage), seed=seed, budget={"max_trials": budget})
    bo["task"]["duration_s"] = duration
    return {"ite": spec_from_data(ite), "bo": spec_from_data(bo)}


def platform_best_after(method: str, trials: list[TrialRecord], duration: float, k: int) -> list[list[float] | None]:
    """The method's best gait after each of its trials."""
    from workers.learner.strategies.observations import best_candidate, collect_observations

    if method == "bo":
        out: list[list[float] | None] = []
        for n in range(1, len(trials) + 1):
            b = best_candidate(collect_observations(trials[:n], GAIT_PARAMS), k)
            out.append(None if b is None else list(b.params))
        return out
    perf = [-t.result.total_cost / duration for t in trials]  # type: ignore[union-attr]
    gaits = [[float(v) for v in t.spec.policy.params] for t in trials]  # type: ignore[union-attr,arg-type]
    return list(best_by_performance(perf, gaits))


def adapt_damage(lab: Any, dname: str, damage: dict[str, float], seeds: list[int], archive: Any, map_name: str,
                 best_gait: list[float], budget: int, duration: float, timeout: float) -> dict[str, Any]:
    """Part 2 for one damage: every method and seed, with the undamaged references."""
    robot = {"name": "biped", **damage}
    t0 = time.perf_counter()
    load0 = os.getloadavg()
    submitted = {(m, s): (spec, lab.submit(spec)) for s in seeds
                 for m, spec in adapt_specs(damage, s, budget, duration, map_name).items()}
    idx, params, _, _ = archive.elites()
    runs: dict[str, list[dict[str, Any]]] = {m: [] for m in METHODS}
    reference: dict[int, float] = {}
    simulated = 0
    for s in seeds:  # in this process while the platform runs its experiments
        intact_checker = Checker({"name": "biped"}, duration, eval_seeds(s))
        reference[s] = intact_checker.check(best_gait)["robust_speed_m_s"]
        simulated += intact_checker.simulated
        checker = Checker(robot, duration, eval_seeds(s))
        as_is = checker.check(best_gait)
        runs["undamaged_best"].append({"seed": s, "trials": 0, "trials_to_recover": 0 if as_is["recovered"] else None,
                                       "recovered_speed_m_s": as_is["robust_speed_m_s"] if as_is["recovered"]
                                       else None, "checks": [{"trials": 0, **as_is}]})
        rng = np.random.default_rng(s)
        rows = rng.choice(len(idx), size=min(budget, len(idx)), replace=False)
        tried = [simulate(robot, duration, params[r], RANDOM_SEED_BASE + 1000 * s + n) for n, r in enumerate(rows)]
        simulated += len(tried)
        rec = recovery(checker, best_by_performance([t["performance"] for t in tried], [params[r] for r in rows]))
        runs["random_niches"].append({"seed": s, "niches": [int(idx[r]) for r in rows], **rec})
        simulated += checker.simulated
        checkers = {s: checker}
        for m in ("ite", "bo"):
            spec, exp = submitted[(m, s)]
            final = exp.wait(timeout=timeout, poll_s=1.0)
            trials = done_trials(exp)
            k = getattr(spec.algorithm, "starts_per_evaluation", 1)
            before = checkers[s].simulated
            rec = recovery(checkers[s], platform_best_after(m, trials, duration, k))
            simulated += checkers[s].simulated - before
            extra: dict[str, Any] = {"experiment_id": exp.id, "state": final.state,
                                     "trials_failed": final.trials_failed}
            if m == "ite":
                extra["niches_tried"] = [int(p.diagnostics["chosen_niche"]) for p in exp.proposals()
                                         if "chosen_niche" in p.diagnostics]
                extra["stopped_by_rule"] = len(trials) < budget
            runs[m].append({"seed": s, **extra, **rec})
        print(json.dumps({"damage": dname, "seed": s, **{m: runs[m][-1]["trials_to_recover"] for m in METHODS}}),
              file=sys.stderr, flush=True)
    figures = {m: method_figures(runs[m], reference) for m in METHODS}
    return {"damage": damage, "figures": figures, "reference_speed_m_s": reference, "runs": runs,
            "wall_s": round(time.perf_counter() - t0, 1), "simulated_in_benchmark": simulated,
            "loadavg_before": [round(v, 2) for v in load0], "loadavg_after": [round(v, 2) for v in os.getloadavg()]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=1, help="maps (map seeds OFFSET..OFFSET+N-1)")
    ap.add_argument("--seed-offset", type=int, default=0, help="first map seed (0 chose the settings)")
    ap.add_argument("--map-trials", type=int, default=10_000, help="trials of each map")
    ap.add_argument("--raw-trials", type=int, default=None, help="map trials re-run for the raw rate (default all)")
    ap.add_argument("--adapt-seeds", type=int, default=10, help="adaptation seeds per damage")
    ap.add_argument("--adapt-seed-offset", type=int, default=0, help="first adaptation seed")
    ap.add_argument("--damages", default="all", help=f"comma-separated of {','.join(DAMAGES)}, or all")
    ap.add_argument("--budget", type=int, default=20, help="adaptation trials per method")
    ap.add_argument("--duration", type=float, default=5.0, help="adaptation trial length, s (the map's: 5)")
    ap.add_argument("--workers", type=int, default=2, help="biped sim worker processes")
    ap.add_argument("--learners", type=int, default=2, help="learner processes")
    ap.add_argument("--timeout", type=float, default=4 * 3600.0, help="per experiment, s")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "damage_biped.json")
    args = ap.parse_args()
    damages = list(DAMAGES) if args.damages == "all" else args.damages.split(",")
    if unknown := [d for d in damages if d not in DAMAGES]:
        ap.error(f"--damages: unknown {unknown}; expected some of {list(DAMAGES)}")
    if min(args.seeds, args.map_trials - 1, args.adapt_seeds, args.budget, args.workers, args.learners) < 1:
        ap.error("--seeds, --adapt-seeds, --budget, --workers, --learners must be positive, --map-trials >= 2")

    t0 = time.monotonic()
    load = LoadSampler()
    res: dict[str, Any] = {
        "benchmark": "damage_biped", "complete": False, "code": commit(ROOT), "targets": TARGETS,
        "setting": {"map_seeds": list(range(args.seed_offset, args.seed_offset + args.seeds)),
                    "map_trials": args.map_trials,
                    "adapt_seeds": list(range(args.adapt_seed_offset, args.adapt_seed_offset + args.adapt_seeds)),
                    "damages": {d: DAMAGES[d] for d in damages}, "budget": args.budget, "duration_s": args.duration,
                    "workers": args.workers, "learners": args.learners, "new_starts": NEW_STARTS,
                    "walks_needed": WALKS_NEEDED, "held_out": "seeds 0-4 chose the settings; 5+ are held out",
                    "recovery": "best gait so far after each trial walks (>= 1 m, no fall) from >= 4 of 5 fresh "
                                "starts (eval_seeds), checked in the benchmark process"},
        "maps": [],
    }

    def write() -> None:
        res["wall_s"] = round(time.monotonic() - t0, 1)
        res["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(),
                          "platform": platform.platform(), "load": load.summary()}
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.write_text(json.dumps(res, indent=2) + "\n")

    tmp = Path(tempfile.mkdtemp(prefix="gplab-damage-biped-"))
    plat = Platform(tmp, "biped", args.workers, learners=args.learners)
    try:
        lab = plat.connect()
        try:
            plat.wait_for_workers(lab)
            for map_seed in res["setting"]["map_seeds"]:
                fig, name, archive = build_map(lab, plat, map_seed, args.map_trials, args.workers, args.raw_trials,
                                               args.timeout)
                fig["meets_targets"] = {
                    "filled_niches": fig["filled_niches"] >= TARGETS["map_filled_niches"],
                    "build_minutes": fig["build_minutes"] <= TARGETS["map_build_minutes"],
                    "lab_over_raw": fig["lab_over_raw"] >= TARGETS["lab_over_raw_rate"]}
                print(json.dumps({k: v for k, v in fig.items() if k not in ("curve", "best_params")}), flush=True)
                ref = reference_gait(archive, args.duration)
                print(json.dumps({"reference_gait": {k: v for k, v in ref.items() if k != "candidates"}}), flush=True)
                entry: dict[str, Any] = {"map": fig, "reference_gait": ref, "adaptation": {}}
                res["maps"].append(entry)
                write()
                for d in damages:
                    entry["adaptation"][d] = adapt_damage(lab, d, DAMAGES[d], res["setting"]["adapt_seeds"], archive,
                                                          name, ref["params"], args.budget, args.duration,
                                                          args.timeout)
                    entry["ite_targets"] = ite_targets({k: v["figures"]["ite"] for k, v in entry["adaptation"].items()})
                    entry["summary"] = {k: {m: {f: v["figures"][m][f] for f in
                                                ("recovered_within", "seeds", "median_trials", "median_speed_ratio")}
                                            for m in METHODS} for k, v in entry["adaptation"].items()}
                    write()
                    print(json.dumps({"damage": d, **entry["summary"][d]}), flush=True)
        finally:
            lab.close()
    finally:
        plat.close()
        shutil.rmtree(tmp, ignore_errors=True)  # a map's trial files: about 0.2 GB per 1000 trials
    res["complete"] = True
    write()
    print(json.dumps({"maps": [{"map": {k: v for k, v in e["map"].items() if k not in ("curve", "best_params")},
                                "ite_targets": e.get("ite_targets"), "summary": e.get("summary")}
                               for e in res["maps"]]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
