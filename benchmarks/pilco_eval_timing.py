"""Seconds per PILCO policy evaluation (predicted J and its gradient) on the cart-pole's shapes, one CPU thread.

What a learning iteration spends its time on: L-BFGS evaluates ``J(theta)`` and ``dJ/dtheta`` about 110
times. This script times one evaluation on the cart-pole benchmark's shapes: state ``[x, x_dot, theta,
theta_dot]`` (angle ``theta``), the GP dynamics model on ``[x, x_dot, theta_dot, sin, cos, u]`` (D = 6, E = 4)
with ``n`` training points, an RBF policy of 50 centres, horizon 30, measurement noise 0.01^2 on the policy's
input, ``costs.cartpole_cost`` (pole 0.6 m). The model's inputs, targets and hyperparameters are random
(seeded): the time of an evaluation depends on the shapes, not on the values.

With ``--baseline PATH`` (a checkout of another commit, e.g. ``git worktree add /tmp/base <commit>``) the same
measurement runs on that checkout's ``workers`` package too, the two alternating in fresh subprocesses, so
both see the same machine load.

    python benchmarks/pilco_eval_timing.py [--n 30,150,300] [--repeats 15] [--baseline PATH]

Prints JSON (per code and n: median and min seconds of the forward pass, the backward pass and both) and
writes ``benchmarks/results/pilco_eval_timing.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from provenance import commit  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "pilco_eval_timing.json"

_CHILD = r"""
import json, sys, time
sys.path.insert(0, sys.argv[1])
import torch
torch.set_num_threads(1)
from workers.algorithms.costs import cartpole_cost
from workers.algorithms.gp.dynamics import GPDynamics
from workers.algorithms.pilco.policy_search import rollout_prediction
from workers.algorithms.pilco.policies import RBFPolicy
DT = torch.float64
n, repeats = int(sys.argv[2]), int(sys.argv[3])
g = torch.Generator().manual_seed(n)
x, y = torch.randn(n, 6, generator=g, dtype=DT), 0.3 * torch.randn(n, 4, generator=g, dtype=DT)
log_hyp = torch.cat([0.5 + 0.2 * torch.randn(6, 4, generator=g, dtype=DT), torch.full((1, 4), -0.5, dtype=DT),
                     torch.full((1, 4), -3.0, dtype=DT)])
model = GPDynamics.from_data(x, y, log_hyp)
m0, s0 = torch.zeros(4, dtype=DT), 0.01 * torch.eye(4, dtype=DT)
policy = RBFPolicy.initial(m0, s0, [10.0], 50, g, angle_idx=(2,))
cost, noise = cartpole_cost(pole_length=0.6), torch.full((4,), 1e-4, dtype=DT)
theta = policy.to_flat().clone().requires_grad_(True)
rows = []
for k in range(repeats + 2):
    t0 = time.perf_counter()
    j = rollout_prediction(m0, s0, model, policy.with_flat(theta), 30, cost, noise).total
    t1 = time.perf_counter()
    torch.autograd.grad(j, theta)
    t2 = time.perf_counter()
    if k >= 2:  # the first two warm the caches
        rows.append((t1 - t0, t2 - t1))
print(json.dumps(rows))
"""


def measure(code: Path, n: int, repeats: int) -> list[tuple[float, float]]:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", _CHILD, str(code), str(n), str(repeats)], capture_output=True,
                         text=True, env=env, check=True, cwd=code)
    return [tuple(r) for r in json.loads(out.stdout.strip().splitlines()[-1])]


def _stats(rows: list[tuple[float, float]]) -> dict[str, float]:
    fwd, bwd = [r[0] for r in rows], [r[1] for r in rows]
    tot = [a + b for a, b in rows]
    return {"forward_s_median": round(statistics.median(fwd), 4), "backward_s_median": round(statistics.median(bwd), 4),
            "total_s_median": round(statistics.median(tot), 4), "total_s_min": round(min(tot), 4)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", default="30,150,300", help="training-set sizes, comma-separated")
    ap.add_argument("--repeats", type=int, default=15, help="timed evaluations per size and code (after 2 warm-ups)")
    ap.add_argument("--rounds", type=int, default=2, help="alternations of the codes per size")
    ap.add_argument("--baseline", type=Path, default=None, help="a checkout of another commit to time as well")
    ap.add_argument("--results", type=Path, default=RESULTS)
    args = ap.parse_args()
    codes = {"this": ROOT} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    sizes = [int(v) for v in args.n.split(",")]
    load = [os.getloadavg()[0]]
    rows: dict[str, dict[int, list[tuple[float, float]]]] = {k: {n: [] for n in sizes} for k in codes}
    for n in sizes:
        for _ in range(args.rounds):
            for name, code in codes.items():
                rows[name][n] += measure(code, n, args.repeats)
                print(f"{name} n={n}: {_stats(rows[name][n])}", file=sys.stderr, flush=True)
    load.append(os.getloadavg()[0])
    res: dict[str, Any] = {
        "benchmark": "pilco_eval_timing",
        "settings": {"horizon": 30, "policy": "rbf, 50 centres", "gp": "exact, D = 6, E = 4", "threads": 1,
                     "repeats": args.repeats, "rounds": args.rounds},
        "codes": {name: {"path": str(code), "commit": commit(code)} for name, code in codes.items()},
        "per_n": {name: {str(n): _stats(r) for n, r in by_n.items()} for name, by_n in rows.items()},
        "load_avg_1min": {"before": round(load[0], 2), "after": round(load[1], 2)},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
    }
    if args.baseline:
        res["speedup_median"] = {str(n): round(res["per_n"]["baseline"][str(n)]["total_s_median"]
                                               / res["per_n"]["this"][str(n)]["total_s_median"], 2) for n in sizes}
    print(json.dumps(res, indent=2))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
