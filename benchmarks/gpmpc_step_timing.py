"""GP-MPC solve time per control step on a cart-pole-sized problem, one CPU thread, per backend.

Problem: state ``[x, x_dot, theta, theta_dot]`` (angle ``theta``, 0 hanging), one force in
``[-10, 10]`` N, GP inputs ``[x, x_dot, theta_dot, sin, cos, u]`` (D = 6), four difference targets.
The data are random states and forces with their next states under PILCO's cart-pole ODE (dt 0.1 s,
RK4); the hyperparameters come from one short seeded fit on 200 of the points. Models: exact GPs
with n in {100, 300} and FITC GPs on 1000 points with M in {50, 100} inducing points (k-means free:
a random subset of the inputs, seeded per setting). Cost: ``costs.cartpole_cost`` (pole 0.6 m, width 0.25 m);
constraint: the wall ``x >= -0.7`` in chance mode (delta 0.05). Per setting, horizon H, iteration cap
and variant: ``--steps`` receding-horizon steps of a balancing run from near upright, leaning, with the
cart by the wall (``MPCController``, warm-started by the shifted plan, measurement variance 1e-4), the
true ODE closing the loop; the control-quality figures are the saturating cost of the final state
(``final_cost``; 0 balanced at the target, 1 far off) and, less sensitive to where an oscillation
happens to end, its mean over the last third of the run (``mean_cost_last_third``).

Variants: ``torch`` (the reference evaluator with SLSQP, the path before the NumPy backend),
``numpy-slsqp`` (the NumPy evaluator with SLSQP), ``numpy`` (the NumPy evaluator with ``mpc_sqp``'s
Gauss-Newton SQP: ``MPCController``'s default) and ``numpy-bfgs`` (the same SQP with the BFGS matrix
carried across control steps).

    python benchmarks/gpmpc_step_timing.py [--steps 30] [--iters 3,10] [--only fitc50,fitc100,exact100]
        [--horizons 10,15] [--variants torch,numpy-slsqp,numpy,numpy-bfgs] [--no-profile]

Prints JSON (per row: p50 / p95 / max solve time per step in ms, iterations, evaluations and
Jacobians per step, feasibility, final cost; per setting the cost of one pass of each evaluator);
writes nothing. Target: p95 <= 50 ms per step on one core.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core for NumPy's BLAS too (set before NumPy loads)
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from workers.algorithms.costs import cartpole_cost  # noqa: E402
from workers.algorithms.gp.dynamics import GPDynamics, GPTrainConfig, build_training_data, train_dynamics  # noqa: E402
from workers.algorithms.mpc import (  # noqa: E402
    LinearConstraint,
    MPCController,
    MPCOptions,
    chance_z,
    constraint_margins,
    predict_controls,
)
from workers.algorithms.mpc.moment_matching_np import gp_arrays  # noqa: E402
from workers.algorithms.mpc.prediction_np import rollout, saturating_arrays  # noqa: E402

DT = torch.float64
STEP_S, POLE, U_MAX = 0.1, 0.6, 10.0
SETTINGS = {"exact100": (100, None), "exact300": (300, None), "fitc50": (1000, 50), "fitc100": (1000, 100)}
#: name: (backend, solver, curvature); "numpy" is MPCController's default
VARIANTS = {"torch": ("torch", "slsqp", "bfgs"), "numpy-slsqp": ("numpy", "slsqp", "bfgs"),
            "numpy": ("numpy", "sqp", "auto"), "numpy-bfgs": ("numpy", "sqp", "bfgs")}


def cartpole_ode(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """PILCO's cart-pole (cart 0.5 kg, pole 0.5 kg, friction 0.1): ``d/dt [x, x_dot, theta, theta_dot]``."""
    mc, mp, l, b, g = 0.5, 0.5, POLE, 0.1, 9.82
    _, xd, th, thd = x.unbind(-1)
    f = u[..., 0]
    s, c = torch.sin(th), torch.cos(th)
    den = 4 * (mc + mp) - 3 * mp * c**2
    xdd = (2 * mp * l * thd**2 * s + 3 * mp * g * s * c + 4 * f - 4 * b * xd) / den
    thdd = (-3 * mp * l * thd**2 * s * c - 6 * (mc + mp) * g * s - 6 * (f - b * xd) * c) / (l * den)
    return torch.stack([xd, xdd, thd, thdd], -1)


def true_step(x: torch.Tensor, u: torch.Tensor, substeps: int = 2) -> torch.Tensor:
    """RK4 over one control period with the force held."""
    h = STEP_S / substeps
    for _ in range(substeps):
        k1 = cartpole_ode(x, u)
        k2 = cartpole_ode(x + 0.5 * h * k1, u)
        k3 = cartpole_ode(x + 0.5 * h * k2, u)
        k4 = cartpole_ode(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def random_data(n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    lo = torch.tensor([-1.0, -2.0, -math.pi, -6.0], dtype=DT)
    x = lo + (-2 * lo) * torch.rand(n, 4, generator=g, dtype=DT)
    u = U_MAX * (2 * torch.rand(n, 1, generator=g, dtype=DT) - 1)
    xn = true_step(x, u)
    ins, outs = zip(*(build_training_data(torch.stack([a, b]), c[None], [2]) for a, b, c in zip(x, xn, u, strict=True)),
                    strict=True)
    return torch.cat(ins), torch.cat(outs)


def pct(v: list[float], q: float) -> float:
    s = sorted(v)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]


def profile_pass(dyn: GPDynamics, horizon: int, repeats: int = 3) -> dict[str, dict[str, float]]:
    """One evaluation's parts at the start state (ms, best of three): torch forward (no graph / recorded) and
    reverse passes; the NumPy pass with values only and with the Jacobian."""
    cost, wall, (m0, s0) = cartpole_cost(pole_length=POLE, width=0.25), WALL, start()
    u0 = torch.linspace(-3.0, 3.0, horizon, dtype=DT)[:, None]

    def forward(u: torch.Tensor) -> torch.Tensor:
        p = predict_controls(m0, s0, u, dyn, [2], cost)
        return torch.cat([p.total[None], constraint_margins(p.means, p.covs, wall, chance_z(0.05))[:, 0]])

    def timed(fn: Any, reps: int = repeats) -> float:
        fn()
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(reps):
                fn()
            best = min(best, 1e3 * (time.perf_counter() - t0) / reps)
        return best

    def recorded() -> tuple[torch.Tensor, torch.Tensor]:
        u = u0.clone().requires_grad_(True)
        return forward(u), u

    def one_row() -> None:
        out, u = recorded()
        torch.autograd.grad(out[0], u)

    def all_rows(batched: bool) -> None:
        out, u = recorded()
        if batched:
            torch.autograd.grad(out, u, torch.eye(out.shape[0], dtype=DT), is_grads_batched=True)
        else:
            for i in range(out.shape[0]):
                torch.autograd.grad(out[i], u, retain_graph=True)

    with torch.no_grad():
        fwd = timed(lambda: forward(u0))
    rec = timed(recorded)
    gp, ca = gp_arrays(dyn), saturating_arrays(cost)
    assert gp is not None and ca is not None
    args = (gp, m0.numpy(), s0.numpy(), u0.numpy(), [2], ca, wall.A.numpy(), wall.b.numpy(), chance_z(0.05))
    return {"torch": {"forward_nograd_ms": fwd, "forward_recorded_ms": rec,
                      "reverse_J_row_ms": timed(one_row) - rec,
                      "reverse_all_rows_batched_ms": timed(lambda: all_rows(True)) - rec,
                      "reverse_all_rows_loop_ms": timed(lambda: all_rows(False)) - rec},
            "numpy": {"values_ms": timed(lambda: rollout(*args, tangents=False), 10 * repeats),
                      "values_and_jacobian_ms": timed(lambda: rollout(*args, tangents=True), 10 * repeats)}}


def start() -> tuple[torch.Tensor, torch.Tensor]:
    """Near upright, leaning, the cart by the wall: a state where the solver has work to do."""
    return torch.tensor([-0.3, 0.0, math.pi - 0.4, 0.0], dtype=DT), torch.diag(torch.full((4,), 1e-4, dtype=DT))


WALL = LinearConstraint.box(4, lower={0: -0.7})


def run_setting(dyn: GPDynamics, horizon: int, steps: int, max_iters: int, tol: float, band: float | None,
                warm: bool, scale: float, variant: str) -> dict[str, Any]:
    backend, solver, curvature = VARIANTS[variant]
    cost = cartpole_cost(pole_length=POLE, width=0.25)
    options = MPCOptions(mode="chance", delta=0.05, max_iters=max_iters, tol=tol, active_band=band,
                         objective_scale=scale, backend=backend, solver=solver, curvature=curvature)
    ctl = MPCController(dyn, [2], cost, horizon, torch.tensor([-U_MAX]), torch.tensor([U_MAX]), WALL, options,
                        warm_start=warm)
    x, s0 = start()
    obs_var = s0.diagonal().clone()
    times, iters, evals, jacs, feas, xs, js, costs = [], [], [], [], [], [], [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        u, sol = ctl.act(x, obs_var)
        times.append(1e3 * (time.perf_counter() - t0))
        iters.append(sol.iterations)
        evals.append(sol.evaluations)
        jacs.append(sol.jacobians)
        feas.append(sol.feasible)
        js.append(sol.expected_cost)
        x = true_step(x, u)
        xs.append(float(x[0]))
        costs.append(float(cost(x)))
    return {"variant": variant, "backend": backend, "solver": solver, "curvature": curvature, "horizon": horizon,
            "max_iters": max_iters,
            "steps": steps, "solve_ms": {"p50": statistics.median(times), "p95": pct(times, 0.95), "max": max(times),
                                         "mean": statistics.fmean(times)},
            "iterations": {"mean": statistics.fmean(iters), "max": max(iters)},
            "evaluations": {"mean": statistics.fmean(evals), "max": max(evals)},
            "jacobians": {"mean": statistics.fmean(jacs), "max": max(jacs)},
            "feasible_fraction": sum(feas) / len(feas), "min_cart_x": min(xs),
            "mean_expected_cost_J": statistics.fmean(js), "final_cost": float(cost(x)),
            "mean_cost_last_third": statistics.fmean(costs[-max(1, steps // 3):]),
            "meets_50ms_p95": pct(times, 0.95) <= 50.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--iters", default="3,10", help="comma-separated SQP iteration caps per control step")
    ap.add_argument("--tol", type=float, default=1e-4, help="SLSQP ftol / the SQP's predicted decrease")
    ap.add_argument("--only", default="fitc50,fitc100,exact100", help="comma-separated subset of " + ",".join(SETTINGS))
    ap.add_argument("--horizons", default="10,15")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated subset of " + ",".join(VARIANTS))
    ap.add_argument("--active-band", type=float, default=None,
                    help="torch: differentiate only constraint rows with margin > -band (m); default: all rows")
    ap.add_argument("--objective-scale", type=float, default=1.0, help="initial curvature guess of J")
    ap.add_argument("--cold", action="store_true", help="start every solve from zero instead of the shifted plan")
    ap.add_argument("--no-profile", action="store_true", help="skip the per-pass breakdown")
    args = ap.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    x_all, y_all = random_data(1000, g)
    fit = train_dynamics(x_all[:200], y_all[:200], g, GPTrainConfig(iterations=60, restarts=1, lr=0.08))
    log_hyp = fit.log_hyp
    results: list[dict[str, Any]] = []
    profiles: list[dict[str, Any]] = []
    for name in args.only.split(","):
        n, m = SETTINGS[name]
        x, y = x_all[:n], y_all[:n]
        pick = torch.Generator().manual_seed(1 + list(SETTINGS).index(name))  # the same points whatever --only says
        inducing = None if m is None else x[torch.randperm(n, generator=pick)[:m]]
        dyn = GPDynamics.from_data(x, y, log_hyp, inducing)
        for h in (int(v) for v in args.horizons.split(",")):
            if not args.no_profile:
                profiles.append({"model": name, "horizon": h, **profile_pass(dyn, h)})
                print(json.dumps(profiles[-1]), file=sys.stderr, flush=True)
            for it in (int(v) for v in args.iters.split(",")):
                for variant in args.variants.split(","):
                    row = {"model": name, "n": n, "inducing": m,
                           **run_setting(dyn, h, args.steps, it, args.tol, args.active_band, not args.cold,
                                         args.objective_scale, variant)}
                    results.append(row)
                    print(json.dumps(row), file=sys.stderr, flush=True)
    print(json.dumps({"torch_threads": torch.get_num_threads(), "torch": torch.__version__,
                      "cpu": platform.processor() or platform.machine(), "tol": args.tol,
                      "active_band": args.active_band, "warm_start": not args.cold,
                      "objective_scale": args.objective_scale, "target_p95_ms": 50.0,
                      "per_pass_ms": profiles, "results": results}, indent=1))


if __name__ == "__main__":
    main()
