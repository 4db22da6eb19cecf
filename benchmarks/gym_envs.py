"""Bring-your-own-robot benchmark: PILCO, GP-MPC and BO on environments nobody here wrote, through the platform.

Every case runs the real platform on loopback (an orchestrator, one worker of the robot's kind and one learner per
run, started fresh), with specs whose robot is a lab's own (``robot: {name: gym, ...}`` or ``{name: mjcf, ...}``):

* ``pendulum``: PILCO on Gymnasium's ``Pendulum-v1`` (its own reset: the angle uniform in [-pi, pi], the rate in
  [-1, 1]; PILCO plans from the moment fit of 256 resets), the reward replaced by a saturating cost on the tip's
  distance to upright (target ``cos theta = 1, sin theta = 0``, width 0.5), measurement noise 0.01, each action
  held for 2 environment steps (control every 0.1 s, as pilco-matlab's pendulum), trials of 5 s; success: the tip
  within 0.2 of upright over the last second. A seed is *solved* at the first successful trial whose policy
  also holds the pendulum up from at least 18 of 20 fresh resets (simulated, not counted as interaction). Target:
  >= 9 of 10 seeds solved within 10 trials.
* ``double_pendulum``: PILCO on a MuJoCo double pendulum written here as an MJCF file (pilco-matlab's set-up: two
  0.5 m, 0.5 kg links, no friction, torques of at most 2 N m on both joints, dt 0.1 s, trials of 3 s, start hanging
  at rest with std 0.1 on the rates and 0.01 on the angles, cost on the tip with width 0.5, noise 0.01); the card
  maps the relative elbow angle to the outer link's absolute angle (``state_map``) and the tip (``task_map``).
  Success: the tip within 0.1 m of upright over the last second. Figures: trials and seconds to success and to
  solved, hit or miss.
* ``inverted_pendulum``: GP-MPC on Gymnasium's ``InvertedPendulum-v5`` (MuJoCo) keeping the cart within a
  constraint ``x <= 0.2`` m while balancing: violations per 100 trials and the per-trial balance rate.
* ``bo``, ``bo_signed``: BO of linear state feedback on ``InvertedPendulum-v5``'s own reward (``cost: reward``)
  against random search at an equal budget, on a symmetric box of gains and on the example's signed box: the best
  return found and the trials to a return of 95 % of the most (75 steps of 0.04 s).

Seeds 0-4 chose the settings; ``--seed-offset 5`` runs the held-out seeds (give it its own ``--results``).

    python benchmarks/gym_envs.py --cases pendulum,double_pendulum,inverted_pendulum,bo [--seeds 5]

Prints JSON and writes ``benchmarks/results/gym_envs.json``: with ``--cases`` naming some cases, the others'
figures already in the file are kept (each case carries its own commit, seeds and load); with ``--seed-offset 5``
a case's held-out figures go in as ``<case>_heldout``.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import math
import os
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
from pilco_common import EVAL_NEEDED, EVAL_STARTS, run_seed  # noqa: E402
from provenance import commit  # noqa: E402

from robots.cards import spec_from_data  # noqa: E402
from schemas.specs import ExperimentSpec  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "gym_envs.json"
#: Control steps of an InvertedPendulum-v5 trial (3 s of 0.04 s): a trial that lasts them kept the pole up.
INVERTED_STEPS = 75
CASES = ("pendulum", "double_pendulum", "inverted_pendulum", "bo", "bo_signed")
NOISE = 0.01

PENDULUM_ALGORITHM: dict[str, Any] = {"kind": "pilco", "policy": "rbf", "n_basis": 30, "initial_random_trials": 1,
                                      "optimiser_iters": 100, "restarts": 1, "gp_iters": 150, "gp_restarts": 2}
DOUBLE_ALGORITHM: dict[str, Any] = {"kind": "pilco", "policy": "rbf", "n_basis": 100, "initial_random_trials": 1,
                                    "optimiser_iters": 100, "restarts": 1, "gp_iters": 150, "gp_restarts": 2}
GPMPC_ALGORITHM: dict[str, Any] = {"kind": "gpmpc", "horizon": 10, "horizon_mode": "fixed", "rti": True,
                                   "constraint_mode": "chance", "delta": 0.05, "sparse_points": 300,
                                   "initial_random_trials": 1, "max_iters": 3}
#: The linear feedback's box on InvertedPendulum-v5 (gains on x, theta, x_dot, theta_dot): ``bo`` a symmetric box,
#: ``bo_signed`` the example's (examples/invertedpendulum-gym-bo.yaml: the signs that push the cart under the pole).
BO_BOXES = {"bo": [[-5.0, 5.0], [-30.0, 30.0], [-5.0, 5.0], [-10.0, 10.0]],
            "bo_signed": [[-2.0, 2.0], [0.0, 20.0], [-2.0, 2.0], [0.0, 5.0]]}


def double_pendulum_xml() -> str:
    """pilco-matlab's double pendulum as MJCF: angles 0 hanging, the elbow relative to the inner link."""
    link = 'type="capsule" size="0.01" mass="0.5" fromto="0 0 0 0 0 -0.5"'
    return f"""<mujoco model="double_pendulum">
  <option timestep="0.01" gravity="0 0 -9.82" integrator="RK4"/>
  <worldbody>
    <body name="inner" pos="0 0 1.2">
      <joint name="shoulder" type="hinge" axis="0 1 0"/>
      <geom {link}/>
      <body name="outer" pos="0 0 -0.5">
        <joint name="elbow" type="hinge" axis="0 1 0"/>
        <geom {link}/>
        <site name="tip" pos="0 0 -0.5"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="tau1" joint="shoulder" ctrlrange="-2 2" ctrllimited="true"/>
    <motor name="tau2" joint="elbow" ctrlrange="-2 2" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


def pendulum_spec(seed: int, trials: int, duration_s: float) -> ExperimentSpec:
    return spec_from_data({
        "name": f"bench-pendulum-{seed}",
        "robot": {"name": "gym", "env_id": "Pendulum-v1", "noise_std": NOISE, "repeat": 2,
                  "states": [{"name": "cos_theta"}, {"name": "sin_theta"}, {"name": "theta_dot"}], "tasks": [{
                      "name": "swingup", "start": "reset", "target": {"cos_theta": 1.0, "sin_theta": 0.0},
                      "weights": {"cos_theta": 1.0, "sin_theta": 1.0}, "success": {"radius": 0.2, "hold_s": 1.0}}]},
        "task": {"name": "swingup", "duration_s": duration_s, "cost_width": 0.5},
        "algorithm": PENDULUM_ALGORITHM, "budget": {"max_trials": trials, "stop_on_success": False},
        "seed": seed})


def double_pendulum_spec(seed: int, trials: int, model: Path) -> ExperimentSpec:
    l = 0.5
    return spec_from_data({
        "name": f"bench-double-pendulum-{seed}",
        "robot": {"name": "mjcf", "model": str(model), "label": "double_pendulum", "joints": ["shoulder", "elbow"],
                  "angles": ["shoulder", "elbow"], "actuators": [{"name": "tau1"}, {"name": "tau2"}],
                  "dt": 0.1, "substeps": 10, "noise_std": NOISE, "tasks": [{
                      "name": "swingup",
                      "start": {"std": {"shoulder": 0.01, "elbow": 0.01, "shoulder_dot": 0.1, "elbow_dot": 0.1}},
                      # r = [q1, q1 + q2]; tip = (l sin r0 + l sin r1, -l cos r0 - l cos r1) against (0, 2 l).
                      "state_map": [[1, 0, 0, 0], [1, 1, 0, 0]], "map_angles": [0, 1],
                      "task_map": [[0, 0, l, 0, l, 0], [0, 0, 0, -l, 0, -l]], "task_target": [0.0, 2 * l],
                      "success": {"radius": 0.1, "hold_s": 1.0}}]},
        "task": {"name": "swingup", "duration_s": 3.0, "cost_width": 0.5},
        "algorithm": DOUBLE_ALGORITHM, "budget": {"max_trials": trials, "stop_on_success": False},
        "seed": seed})


def inverted_spec(seed: int, trials: int, kind: str, box: list[list[float]] | None = None) -> ExperimentSpec:
    robot: dict[str, Any] = {"name": "gym", "env_id": "InvertedPendulum-v5",
                             "noise_std": NOISE if kind == "gpmpc" else 0.0,
                             "states": [{"name": "x"}, {"name": "theta", "angle": True}, {"name": "x_dot"},
                                        {"name": "theta_dot"}]}
    if kind == "gpmpc":
        robot["tasks"] = [{"name": "balance", "start": "reset", "target": {}, "weights": {"x": 1.0, "theta": 4.0},
                           "constraints": [{"coeffs": {"x": 1.0}, "upper": 0.2}],
                           "success": {"radius": 0.1, "hold_s": 1.0}}]
        algorithm: dict[str, Any] = dict(GPMPC_ALGORITHM)
        task = {"name": "balance", "duration_s": 3.0, "cost_width": 0.5}
    else:
        robot["tasks"] = [{"name": "task", "start": "reset", "cost": "reward", "success": {"return_above": 70.0}}]
        algorithm = ({"kind": "bo", "bounds": box, "initial_trials": 4, "batch_size": 1} if kind == "bo"
                     else {"kind": "random", "bounds": box, "policy": "linear"})
        task = {"name": "task", "duration_s": 3.0}
    return spec_from_data({"name": f"bench-inverted-{kind}-{seed}", "robot": robot, "task": task,
                           "algorithm": algorithm, "budget": {"max_trials": trials, "stop_on_success": False},
                           "seed": seed})


def run_platform(kind: str, specs: list[ExperimentSpec], timeout_s: float) -> list[dict[str, Any]]:
    """Every spec on one fresh platform (one worker of ``kind``, one learner): per experiment its trials' rows."""
    tmp = Path(tempfile.mkdtemp(prefix="gplab-gym-bench-"))
    plat = Platform(tmp, kind, workers=1)
    out = []
    try:
        lab = plat.connect()
        try:
            plat.wait_for_workers(lab)
            for spec in specs:
                t0, load0 = time.perf_counter(), os.getloadavg()[0]
                exp = lab.submit(spec)
                final = exp.wait(timeout=timeout_s, poll_s=1.0)
                rows = [{"trial": t.index + 1, "cost": round(t.result.total_cost, 3), "success": t.result.success,
                         "violated": t.result.violated, "steps": t.result.steps,
                         "return": round(-t.result.total_cost, 3), "failure": t.result.failure_reason}
                        for t in exp.trials() if t.result is not None]
                out.append({"seed": spec.seed, "state": final.state, "wall_s": round(time.perf_counter() - t0, 1),
                            "load_avg_1min": {"before": round(load0, 2), "after": round(os.getloadavg()[0], 2)},
                            "trials": rows})
                print(json.dumps({"experiment": spec.name, "state": final.state, "trials": len(rows)}),
                      file=sys.stderr, flush=True)
        finally:
            lab.close()
    finally:
        plat.close()
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def pilco_case(specs: list[ExperimentSpec], timeout_s: float, trials: int) -> dict[str, Any]:
    """PILCO seeds through :func:`pilco_common.run_seed`: each runs until one trial past its first success (or its
    budget), and every successful trial's policy is tried from fresh starts."""
    per_seed = []
    for spec in specs:
        load0 = os.getloadavg()[0]
        res = run_seed(spec, timeout_s, extra_trials=1)  # stop one trial past the first success
        res["load_avg_1min"] = {"before": round(load0, 2), "after": round(os.getloadavg()[0], 2)}
        per_seed.append({k: v for k, v in res.items() if k != "iterations"})
        print(json.dumps({k: res[k] for k in ("seed", "success", "trials_to_success", "solved", "trials_to_solved",
                                               "interaction_s_to_solved", "wall_s")}), file=sys.stderr, flush=True)
    solved = [s for s in per_seed if s["solved"] and s["trials_to_solved"] <= trials]
    inf = math.inf
    return {"per_seed": per_seed, "summary": {
        "seeds": len(per_seed), "solved_within_trials": len(solved),
        "median_trials_to_solved": _median([s["trials_to_solved"] or inf for s in per_seed]),
        "median_interaction_s_to_solved": _median([s["interaction_s_to_solved"] or inf for s in per_seed]),
        "median_trials_to_success": _median([s["trials_to_success"] or inf for s in per_seed]),
        "median_wall_s_per_seed": _median([s["wall_s"] for s in per_seed]),
        "note": f"solved: a successful trial whose policy succeeds from >= {EVAL_NEEDED} of {EVAL_STARTS} fresh "
                "starts (simulated); a seed never solved counts as infinitely many trials in the medians"}}


def _median(values: list[float]) -> float | None:
    return None if not values else (v if math.isfinite(v := float(statistics.median(values))) else None)


def gpmpc_summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    rows = [r for run in runs for r in run["trials"]]
    model = [r for r in rows if r["trial"] > 1]  # after the random first trial
    return {"trials": len(rows), "violations": sum(r["violated"] for r in rows),
            "violations_per_100_trials": round(100.0 * sum(r["violated"] for r in rows) / max(1, len(rows)), 1),
            "balance_rate_after_trial_1": round(sum(r["success"] for r in model) / max(1, len(model)), 3),
            "full_trial_rate_after_trial_1": round(sum(r["failure"] is None and not r["violated"]
                                                       and r["steps"] == INVERTED_STEPS for r in model)
                                                   / max(1, len(model)), 3),
            "failures": sum(r["failure"] is not None for r in rows)}


def bo_summary(runs: list[dict[str, Any]], good: float) -> dict[str, Any]:
    best = [max((r["return"] for r in run["trials"]), default=None) for run in runs]
    first = [next((r["trial"] for r in run["trials"] if r["return"] >= good), None) for run in runs]
    return {"best_return_per_seed": best, "median_best_return": _median([b for b in best if b is not None]),
            "trials_to_good_per_seed": first, "good_return": good,
            "seeds_reaching_good": sum(f is not None for f in first)}


def run_case(case: str, seeds: range, args: argparse.Namespace) -> dict[str, Any]:
    started = {"commit": commit(ROOT), "seeds": [seeds.start, seeds.stop - 1],
               "seeds_role": "held out" if seeds.start >= 5 else "settings chosen on these",
               "load_avg_1min_at_start": round(os.getloadavg()[0], 2)}
    if case == "pendulum":
        specs = [pendulum_spec(s, args.trials, args.pendulum_duration) for s in seeds]
        res = pilco_case(specs, args.timeout, args.trials)
        res["settings"] = {"algorithm": PENDULUM_ALGORITHM, "duration_s": args.pendulum_duration, "noise": NOISE,
                           "target": ">= 9 of 10 seeds solved within 10 trials"}
    elif case == "double_pendulum":
        tmp = Path(tempfile.mkdtemp(prefix="gplab-dp-"))
        model = tmp / "double_pendulum.xml"
        model.write_text(double_pendulum_xml())
        specs = [double_pendulum_spec(s, args.trials, model) for s in seeds]
        res = pilco_case(specs, args.timeout, args.trials)
        res["settings"] = {"algorithm": DOUBLE_ALGORITHM, "model": double_pendulum_xml(), "noise": NOISE}
        shutil.rmtree(tmp, ignore_errors=True)
    elif case == "inverted_pendulum":
        runs = run_platform("gym", [inverted_spec(s, args.trials, "gpmpc") for s in seeds], args.timeout)
        res = {"per_seed": runs, "summary": gpmpc_summary(runs),
               "settings": {"algorithm": GPMPC_ALGORITHM, "constraint": "x <= 0.2 m", "duration_s": 3.0}}
    elif case in BO_BOXES:
        box = BO_BOXES[case]
        runs = {m: run_platform("gym", [inverted_spec(s, args.bo_trials, m, box) for s in seeds], args.timeout)
                for m in ("bo", "random")}
        res = {"per_seed": runs, "summary": {m: bo_summary(r, 0.95 * 75) for m, r in runs.items()},
               "settings": {"bounds": box, "budget": args.bo_trials, "duration_s": 3.0,
                            "max_return": 75, "note": "a return of 1 per step alive, 75 steps of 0.04 s"}}
    else:
        raise SystemExit(f"unknown case {case!r}; expected some of {', '.join(CASES)}")
    res["provenance"] = started | {"load_avg_1min_at_end": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated cases to run")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--seed-offset", type=int, default=0)
    ap.add_argument("--trials", type=int, default=10, help="trials per seed of the PILCO and GP-MPC cases")
    ap.add_argument("--bo-trials", type=int, default=20, help="trials per seed of BO and of random search")
    ap.add_argument("--pendulum-duration", type=float, default=5.0, help="Pendulum-v1 trial length, s")
    ap.add_argument("--timeout", type=float, default=3600.0, help="give up on an experiment after this many s")
    ap.add_argument("--results", type=Path, default=RESULTS)
    args = ap.parse_args()
    seeds = range(args.seed_offset, args.seed_offset + args.seeds)
    ran: dict[str, Any] = {}
    for case in [c.strip() for c in args.cases.split(",") if c.strip()]:
        ran[case] = run_case(case, seeds, args)
        # Stored after each case: a crash keeps the others.
        out = store(args.results, case if seeds.start < 5 else f"{case}_heldout", ran[case])
    print(json.dumps(out, indent=2))
    return 0


def store(path: Path, case: str, figures: dict[str, Any]) -> dict[str, Any]:
    """Put ``case``'s figures into the results file, keeping the other cases there (runs of other cases may write it
    at the same time: the file is read and written under a lock)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(Path(tempfile.gettempdir()) / f"{path.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        stored = json.loads(path.read_text()) if path.exists() else {}
        out = {"benchmark": "gym_envs", "cases": {**stored.get("cases", {}), case: figures}}
        path.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    raise SystemExit(main())
