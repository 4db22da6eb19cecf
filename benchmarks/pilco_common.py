"""What the PILCO benchmarks share: one seed through the real platform, and its per-trial summary.

:func:`run_seed` starts a fresh :class:`harness.Platform` (orchestrator, one worker of the robot and
one learner on a free loopback port), submits the spec, waits for the experiment's end and reads back every trial, every
proposal and every trial's MCAP file. :func:`summarise_seed` turns that into the figures a PILCO
benchmark reports: trials and interaction seconds until the first success, wall clock per learning
iteration and for the run, and the calibration of the predictions (the fraction of real states
inside the predicted mean +- 2 sigma of the proposal that produced the trial).

A lucky rollout is not a solved task: with ``extra_trials`` the run goes on that many trials past the
first success (and is then cancelled), and :func:`evaluate_policy` runs every successful trial's policy
from :data:`EVAL_STARTS` fresh starts drawn from the task's start distribution, in simulation (not
counted as interaction). A seed is **solved** at trial k when trial k succeeds and its policy succeeds
from at least :data:`EVAL_NEEDED` of those starts.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from harness import Platform  # noqa: E402
from provenance import commit  # noqa: E402

from schemas.messages import Proposal, RolloutJob, TrialRecord  # noqa: E402
from schemas.predictions import PredictedTrajectory  # noqa: E402
from schemas.specs import ExperimentSpec  # noqa: E402
from workers.recording import read_trial_mcap  # noqa: E402
from workers.sim.rollout import run_rollout  # noqa: E402

#: Fresh starts each successful policy is evaluated from, and how many it must succeed from.
EVAL_STARTS = 20
EVAL_NEEDED = 18


def evaluate_policy(spec: ExperimentSpec, trial: TrialRecord, starts: int = EVAL_STARTS) -> int:
    """How many of ``starts`` fresh rollouts of ``trial``'s policy succeed (in-process, the worker's rollout
    code, each from its own start drawn from the task's start distribution, with the robot's noise)."""
    wins = 0
    for k in range(starts):
        eval_seed = 1_000_003 * (spec.seed + 1) + 1_009 * trial.index + k  # apart from every trial's seed
        job = RolloutJob(experiment_id="evaluation", trial_index=trial.index, robot=spec.robot_for(trial.spec.variant),
                         task=spec.task, trial=trial.spec.model_copy(update={"seed": eval_seed}), record=False)
        wins += bool(run_rollout(job).result.success)
    return wins


def calibration(proposal: Proposal, states: np.ndarray, noise_std: float = 0.0) -> float | None:
    """Fraction of the entries of ``states`` ``(T+1, S)`` within the predicted mean +- 2 sigma; with
    ``noise_std`` the sigma is that of a measurement, ``sqrt(sigma^2 + noise_std^2)``."""
    inside = _inside(proposal, states, noise_std)
    return None if inside is None else float(np.mean(inside))


def _inside(proposal: Proposal, states: np.ndarray, noise_std: float) -> np.ndarray | None:
    pred = proposal.predictions
    if not isinstance(pred, PredictedTrajectory):
        return None
    mu, sd = np.asarray(pred.means), np.asarray(pred.std_devs())
    k = min(len(mu), len(states))
    return np.abs(states[:k] - mu[:k]) <= 2.0 * np.sqrt(sd[:k] ** 2 + noise_std**2)


def calibration_detail(proposal: Proposal, states: np.ndarray, noise_std: float) -> dict[str, Any] | None:
    """Where the predictions miss: the latent +- 2 sigma fraction per state dimension and per third of the
    trial, and the fraction with the measurement noise in sigma (``states`` are measurements)."""
    latent, obs = _inside(proposal, states, 0.0), _inside(proposal, states, noise_std)
    if latent is None or obs is None:
        return None
    thirds = np.array_split(np.arange(latent.shape[0]), 3)
    return {"per_dim": [round(float(x), 3) for x in latent.mean(0)],
            "per_third": [round(float(latent[t].mean()), 3) for t in thirds],
            "with_noise": round(float(obs.mean()), 3)}


def summarise_seed(seed: int, trials: list[TrialRecord], proposals: list[Proposal], files: dict[int, bytes],
                   wall_s: float, state: str, spec: ExperimentSpec | None = None) -> dict[str, Any]:
    """Per-seed figures: first success (trials, interaction s), first solved trial (with ``spec``: every
    successful policy evaluated from fresh starts), learning times, calibration, per-trial rows."""
    by_iteration = {p.iteration: p for p in proposals}
    rows, interaction, first, solved = [], 0.0, None, None
    calib_all: list[float] = []
    details: list[dict[str, Any]] = []
    noise = float(spec.robot.noise_std) if spec is not None else 0.0
    for t in trials:
        r = t.result
        interaction += r.interaction_s if r is not None else 0.0
        p = by_iteration.get(t.spec.iteration)
        traj = read_trial_mcap(files[t.index]).trajectory if p is not None and t.index in files else None
        c = calibration(p, traj.states) if p is not None and traj is not None else None
        if c is not None and p is not None and traj is not None:
            calib_all.append(c)
            detail = calibration_detail(p, traj.states, noise)
            if detail is not None:
                details.append(detail | {"success": bool(r and r.success)})
        wins = evaluate_policy(spec, t) if spec is not None and r is not None and r.success else None
        rows.append({"trial": t.index, "policy": t.spec.policy.kind, "cost": r.total_cost if r else None,
                     "success": bool(r and r.success), "interaction_s": round(interaction, 3),
                     "gp_n_points": p.diagnostics.get("n_points") if p else None,
                     "gp_sparse": bool(p.diagnostics.get("gp_sparse")) if p else None,
                     "expected_cost_before": p.expected_cost_before if p else None,
                     "expected_cost_after": p.expected_cost_after if p else None,
                     "calibration_2sigma": c, "fresh_start_successes": wins})
        if first is None and r is not None and r.success:
            first = (t.index + 1, round(interaction, 3))
        if solved is None and wins is not None and wins >= EVAL_NEEDED:
            solved = (t.index + 1, round(interaction, 3))
    learn = [{"iteration": p.iteration, "learn_wall_s": round(p.diagnostics.get("learn_wall_s", math.nan), 2),
              "gp_s": round(p.diagnostics.get("gp_seconds", 0.0), 2),
              "opt_s": round(p.diagnostics.get("opt_seconds", 0.0), 2),
              "gp_hyp_s": _rounded(p.diagnostics.get("gp_hyp_seconds")),
              "gp_inducing_s": _rounded(p.diagnostics.get("gp_inducing_seconds")),
              "gp_sparse": bool(p.diagnostics.get("gp_sparse")),
              "fitc_nlml_before": p.diagnostics.get("fitc_nlml_before"),
              "fitc_nlml_after": p.diagnostics.get("fitc_nlml_after"),
              "fitc_evaluations": p.diagnostics.get("fitc_evaluations"),
              "evaluations": p.diagnostics.get("evaluations"), "n_points": p.diagnostics.get("n_points"),
              "screen_chosen": p.diagnostics.get("screen_chosen"), "reinitialised": p.diagnostics.get("reinitialised"),
              "message": p.message} for p in proposals]
    return {
        "seed": seed,
        "state": state,
        "success": first is not None,
        "trials_to_success": first[0] if first else None,
        "interaction_s_to_success": first[1] if first else None,
        "solved": solved is not None,
        "trials_to_solved": solved[0] if solved else None,
        "interaction_s_to_solved": solved[1] if solved else None,
        "trials": len(trials),
        "wall_s": round(wall_s, 1),
        "learn_wall_s_total": round(sum(x["learn_wall_s"] for x in learn if math.isfinite(x["learn_wall_s"])), 1),
        "calibration_2sigma": round(float(np.mean(calib_all)), 3) if calib_all else None,
        "calibration_detail": _detail_summary(details),
        "iterations": learn,
        "per_trial": rows,
    }


def _detail_summary(details: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Means over a seed's trials of :func:`calibration_detail`, and the latent fraction on successful and failed
    trials apart."""
    if not details:
        return None

    def mean(rows: list[list[float]]) -> list[float]:
        return [round(float(x), 3) for x in np.mean(np.asarray(rows), 0)]

    by = {k: [float(np.mean(d["per_dim"])) for d in details if d["success"] is k] for k in (True, False)}
    return {"per_dim": mean([d["per_dim"] for d in details]), "per_third": mean([d["per_third"] for d in details]),
            "with_noise": round(float(np.mean([d["with_noise"] for d in details])), 3),
            "successful_trials": round(float(np.mean(by[True])), 3) if by[True] else None,
            "failed_trials": round(float(np.mean(by[False])), 3) if by[False] else None}


def _rounded(value: float | None) -> float | None:
    return None if value is None else round(value, 2)


def run_seed(spec: ExperimentSpec, timeout_s: float, extra_trials: int | None = None) -> dict[str, Any]:
    """Run one experiment on a fresh orchestrator + one worker of ``spec.robot`` + one learner.

    ``extra_trials``: cancel the experiment once this many trials have finished after its first success
    (``None``: run until it ends by itself).

    Returns:
        :func:`summarise_seed` of the run, every successful policy evaluated from fresh starts; ``wall_s``
        counts from submission to the experiment's end (the processes' start-up is left out).
    """
    tmp = Path(tempfile.mkdtemp(prefix="gplab-pilco-bench-"))
    platform_ = Platform(tmp, spec.robot.name, workers=1)
    try:
        lab = platform_.connect()
        try:
            platform_.wait_for_workers(lab)
            t0 = time.perf_counter()
            exp = lab.submit(spec)
            final = exp.wait(timeout=timeout_s, poll_s=0.5) if extra_trials is None else \
                wait_past_success(exp, extra_trials, timeout_s)
            wall = time.perf_counter() - t0
            trials, proposals = exp.trials(), exp.proposals()
            files = {t.index: exp.trial_data(t.index) for t in trials if t.result is not None}
        finally:
            lab.close()
        return summarise_seed(spec.seed, trials, proposals, files, wall, final.state, spec)
    finally:
        platform_.close()
        shutil.rmtree(tmp, ignore_errors=True)


def wait_past_success(exp: Any, extra_trials: int, timeout_s: float) -> Any:
    """Wait until ``extra_trials`` trials have finished after the first successful one (then cancel the
    experiment) or the experiment ends; its final status."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = exp.status()
        done = [t for t in exp.trials() if t.result is not None]
        wins = [t.index for t in done if t.result.success]
        if status.state != "running":
            return status
        if wins and sum(t.index > wins[0] for t in done) >= extra_trials:
            return exp.cancel()
        time.sleep(0.5)
    raise TimeoutError(f"experiment still running after {timeout_s:g} s")


def add_arguments(ap: argparse.ArgumentParser, results: Path, seeds: int, timeout_s: float) -> None:
    """The options every PILCO benchmark takes: seeds, first seed, timeout, algorithm overrides, results file."""
    ap.add_argument("--seeds", type=int, default=seeds, help="number of seeds")
    ap.add_argument("--seed-offset", type=int, default=0, help="first seed")
    ap.add_argument("--timeout", type=float, default=timeout_s, help="give up on a seed after this many seconds")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override an algorithm setting (JSON value), e.g. --set optimiser_iters=150")
    ap.add_argument("--results", type=Path, default=results)
    ap.add_argument("--noise", type=float, default=0.01,
                    help="measurement noise std on every state dimension (default 0.01, as pilco-matlab)")
    ap.add_argument("--extra-trials", type=int, default=1,
                    help="trials run past the first success before the experiment is cancelled (default 1)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="seeds run at once, each on its own processes (default 1: one after the other); the "
                    "interaction figures do not change, the timings are then shared-CPU timings")


def overrides(items: list[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` items as a dict (values parsed as JSON)."""
    out: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition("=")
        out[key] = json.loads(value)
    return out


def run_seeds(args: argparse.Namespace, make_spec: Callable[[int], ExperimentSpec],
              extra: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Run seeds ``seed_offset .. seed_offset + seeds - 1`` one after the other, each on fresh processes.

    ``extra(res)`` may add figures to a seed's result; the load average before and after is recorded,
    and one line per seed goes to stderr as it finishes.
    """
    seeds = []
    numbers = range(args.seed_offset, args.seed_offset + args.seeds)
    jobs = max(1, int(getattr(args, "jobs", 1)))
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) if jobs > 1 else None
    load_start = os.getloadavg()[0]
    futures = {seed: pool.submit(run_seed, make_spec(seed), args.timeout, args.extra_trials)
               for seed in numbers} if pool is not None else {}
    for seed in numbers:
        load_before = load_start if pool is not None else os.getloadavg()[0]
        res = futures[seed].result() if pool is not None else run_seed(make_spec(seed), args.timeout,
                                                                        args.extra_trials)
        if extra is not None:
            extra(res)
        res["load_avg_1min"] = {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)}
        res["seeds_run_at_once"] = jobs
        seeds.append(res)
        brief = ("seed", "success", "trials_to_success", "interaction_s_to_success", "solved",
                 "interaction_s_to_solved", "wall_s", "calibration_2sigma", "load_avg_1min")
        print(json.dumps({k: res[k] for k in brief}), file=sys.stderr, flush=True)
    if pool is not None:
        pool.shutdown()
    return seeds


#: The checkout's commit when the benchmark started (the code its processes run).
COMMIT_AT_START = commit(ROOT)


def write_results(res: dict[str, Any], path: Path) -> None:
    """Add the machine, print the JSON and write it to ``path``."""
    res["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
                      "note": "shared machine: other work may run beside the benchmark (see load_avg_1min per seed)"}
    res["commit"] = {"at_start": COMMIT_AT_START, "at_end": commit(ROOT)}
    print(json.dumps(res, indent=2))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=2) + "\n")
