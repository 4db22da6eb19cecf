"""Store-scale benchmark: the orchestrator with 100k trials in one experiment, and a biped trial file's bytes.

Fills a real SQLite store (the orchestrator's own :class:`~orchestrator.server.store.Store`, ``synchronous=FULL``)
with one MAP-Elites experiment (``record: summary``) of ``--trials`` biped trials: all but the last ``--batch``
finished (each with its duty-factor descriptor and its rollout job done, a proposal per batch holding that
batch's gait specs), the last batch queued, directly through the store's API in transactions of 10,000 rows
(driving 10^5 leases through the engine would measure the fill, not the reads). Then it opens the
orchestrator's engine on that file and times:

* ``startup_s``: the engine's start-up (migrations, the in-memory index rebuilt from the store, the start-up
  check that every running experiment's stored rows parse);
* ``status_ms``: ``orch/status`` of the running experiment (its counts and aggregates from the engine's index,
  no row read), and ``status_sql_ms`` the same counted in SQL (what every status did before, and what a
  finished experiment's first status does);
* ``startup_parts_s``: the start-up's two scans on their own (the check that every stored row parses, the
  index rebuild), and ``restart_s`` the start-up after that, which reads again only the rows the first check
  could not mark as final (here the open batch);
* ``trials_page_ms``: one ``orch/trials`` page (the default 1000 trials and 10 proposals) at the start and at
  the end of the experiment, and ``all_pages_s``: paging through every trial and proposal;
* ``before_whole_read_s``: what the endpoint did before pages (every trial record and every proposal of the
  experiment parsed per request), measured on the same store in the same run;
* ``lease_complete_ms``: a sim worker's lease and completion through the engine, each in its own durable
  transaction (a commit and its fsync), on top of the 100k trials; and the learn job's trial read (the trials
  since the learner's last job: a key range now, the whole table filtered in Python before).

And it writes one real biped walk trial (``--duration`` s, the reference gait) both ways, ``record: steps`` and
``record: summary``, and reports the bytes of each and their extrapolation to ``--trials`` trials.

    python benchmarks/store_scale.py [--trials 100000] [--batch 500] [--reps 20]

Prints JSON and writes ``benchmarks/results/store_scale.json`` with the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import workers.sim.gait  # noqa: E402, F401  (registers the "gait" policy kind)
from benchmarks.provenance import commit  # noqa: E402
from orchestrator.server.artifacts import ArtifactStore  # noqa: E402
from orchestrator.server.engine import Engine  # noqa: E402
from orchestrator.server.index import Index  # noqa: E402
from orchestrator.server.queries import Queries  # noqa: E402
from orchestrator.server.store import Store  # noqa: E402
from robots.biped.card import GAIT_BOUNDS  # noqa: E402
from robots.biped.gait import REFERENCE_GAIT  # noqa: E402
from robots.cards import load_spec  # noqa: E402
from schemas.messages import (  # noqa: E402
    Completion,
    LeaseRequest,
    Proposal,
    RolloutJob,
    TrialResult,
    TrialsRequest,
    WorkerDescriptor,
)
from schemas.specs import ExperimentSpec, GaitPolicySpec, TrialSpec  # noqa: E402
from workers.recording import write_trial_mcap  # noqa: E402
from workers.sim.rollout import run_rollout  # noqa: E402

SIM = WorkerDescriptor(worker_id="sim-bench", role="sim", robot="biped")
CHUNK = 10_000


def _ms(samples: list[float]) -> dict[str, float]:
    return {"median": round(statistics.median(samples) * 1e3, 3), "max": round(max(samples) * 1e3, 3),
            "n": len(samples)}


def _timed(fn, reps: int) -> list[float]:  # type: ignore[no-untyped-def]
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def fill(store: Store, exp_id: str, n: int, batch: int, seed: int) -> int:
    """``n`` finished trials in batches of ``batch`` (a done learn job and a proposal each), then one open batch
    of queued trials with queued rollout jobs; returns the next learn iteration."""
    rng = np.random.default_rng(seed)
    now, idx, iteration = 1000.0, 0, 1
    store.db.execute("UPDATE jobs SET state='done' WHERE experiment_id=?", (exp_id,))  # the submit's learn job
    while idx < n + batch:
        with store.transaction():
            for _ in range(CHUNK // batch):
                if idx >= n + batch:
                    break
                gaits = [[float(rng.uniform(a, b)) for a, b in GAIT_BOUNDS] for _ in range(batch)]
                specs = [TrialSpec(policy=GaitPolicySpec(params=g), seed=idx + k, iteration=iteration)
                         for k, g in enumerate(gaits)]
                store.insert_proposal(exp_id, iteration - 1, Proposal(iteration=iteration - 1,
                                                                      trials=specs).model_dump_json(), now)
                open_batch = idx >= n
                for spec in specs:
                    store.insert_trial(exp_id, idx, spec.model_dump_json(), iteration)
                    job = store.insert_job(exp_id, "rollout", "biped", idx, None, now)
                    if not open_batch:
                        r = TrialResult(total_cost=float(-rng.random()), success=False, steps=250, interaction_s=5.0,
                                        descriptor=rng.random(2).round(3).tolist())
                        store.complete_trial(exp_id, idx, r.model_dump(mode="json"), f"trials/{idx:05d}.mcap",
                                             SIM.worker_id, mcap_size=10_000, mcap_sha256="0" * 64)
                        store.finish_job(job, "done", now)
                    idx += 1
                if not open_batch:
                    iteration += 1
        store.set_iteration(exp_id, iteration - 1, False)
    return iteration - 1


def trial_bytes(duration_s: float) -> dict[str, object]:
    """One biped walk trial of the reference gait recorded both ways."""
    out: dict[str, object] = {"robot": "biped", "task": "walk", "duration_s": duration_s}
    for mode in ("steps", "summary"):
        job = RolloutJob.model_validate(dict(
            experiment_id="bytes", trial_index=0, robot=dict(name="biped"),
            task=dict(name="walk", duration_s=duration_s),
            trial=dict(policy=dict(kind="gait", params=list(REFERENCE_GAIT)), seed=0), record_mode=mode))
        traj = run_rollout(job)
        out[f"{mode}_bytes"] = len(write_trial_mcap(job, traj))
        out["steps"] = traj.steps
    out["ratio"] = round(int(out["steps_bytes"]) / int(out["summary_bytes"]), 2)  # type: ignore[call-overload]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100_000)
    ap.add_argument("--batch", type=int, default=500)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--duration", type=float, default=5.0, help="the biped trial's length for the bytes (s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "store_scale.json")
    args = ap.parse_args()
    load_before = os.getloadavg()
    res: dict[str, object] = {"benchmark": "store_scale", "commit": commit(ROOT), "host": platform.node(),
                              "cpus": os.cpu_count(), "trials": args.trials, "batch": args.batch, "reps": args.reps,
                              "seed": args.seed}
    res["trial_file"] = tb = trial_bytes(args.duration)
    for mode in ("steps", "summary"):
        tb[f"{mode}_gb_for_{args.trials}"] = round(int(tb[f"{mode}_bytes"]) * args.trials / 1e9, 3)  # type: ignore[call-overload]
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        data = load_spec(ROOT / "examples" / "biped-map-elites.yaml").model_dump(mode="json")
        data["budget"]["max_trials"] = args.trials
        spec = ExperimentSpec.model_validate(data | {"record": "summary", "algorithm": data["algorithm"] | {
            "batch_size": args.batch}})
        done = args.trials - args.batch
        e = Engine(Store(tmp / "gplab.db"), ArtifactStore(tmp))
        with e.store.transaction():
            exp = e.submit(spec, "bench", None)
        t0 = time.perf_counter()
        fill(e.store, exp, done, args.batch, args.seed)
        res["fill_s"] = round(time.perf_counter() - t0, 2)
        e.store.close()
        res["db_mb"] = round(sum(f.stat().st_size for f in tmp.glob("gplab.db*")) / 1e6, 1)
        t0 = time.perf_counter()
        e = Engine(Store(tmp / "gplab.db"), ArtifactStore(tmp))
        res["startup_s"] = round(time.perf_counter() - t0, 3)
        assert e.quarantined == [], e.quarantined
        q = e.queries
        res["startup_parts_s"] = {  # the two scans of the start-up, again on their own
            "rows_check": round(min(_timed(lambda: q.unreadable(exp), 1)), 3),
            "index_rebuild": round(min(_timed(lambda: Index.rebuild(e.store), 1)), 3)}
        res["status_sql_ms"] = _ms(_timed(lambda: Queries(e.store, e.artifacts).status(exp), 3))  # before: SQL
        status = q.status(exp)[0]
        assert status.trials_done == done and status.trials_queued == args.batch, status
        res["status_ms"] = _ms(_timed(lambda: q.status(exp), args.reps))
        first = q.trials_page(TrialsRequest(experiment_id=exp))
        assert len(first.trials) == 1000 and first.next_since == 1000, first.next_since
        end = args.trials - 1000
        res["trials_page_ms"] = {
            "first": _ms(_timed(lambda: q.trials_page(TrialsRequest(experiment_id=exp)), args.reps)),
            "last": _ms(_timed(lambda: q.trials_page(TrialsRequest(experiment_id=exp, since=end,
                                                                   proposals_since=10**9)), args.reps)),
            "page_bytes": len(first.model_dump_json())}

        def page_all() -> int:
            n = 0
            since: int | None = 0
            psince: int | None = 0
            while since is not None or psince is not None:
                r = q.trials_page(TrialsRequest(experiment_id=exp, since=since or 0, limit=1000 if since is not None
                                                else 0, proposals_since=psince or 0,
                                                proposals_limit=10 if psince is not None else 0))
                n += len(r.trials)
                since = r.next_since if since is not None else None
                psince = r.next_proposals_since if psince is not None else None
            return n

        assert page_all() == args.trials
        res["all_pages_s"] = round(min(_timed(page_all, 3)), 3)
        res["before_whole_read_s"] = round(min(_timed(lambda: (q.trial_records(exp), q.proposals(exp)), 3)), 3)
        since = done
        res["learn_job_trial_read_ms"] = {
            "now_key_range": _ms(_timed(lambda: q.trial_records(exp, since=since), args.reps)),
            "before_whole_table": _ms(_timed(lambda: [r for r in e.store.trials(exp) if r.idx >= since], 3))}
        lease_s, complete_s = [], []
        for k in range(min(args.reps * 5, args.batch)):
            t0 = time.perf_counter()
            with e.store.transaction():
                lease = e.lease(LeaseRequest(worker=SIM))
            lease_s.append(time.perf_counter() - t0)
            assert lease is not None and isinstance(lease.job, RolloutJob), (k, lease)
            assert lease.job.record_mode == "summary", (lease.job.record_mode, e.ledger.spec(exp).record)
            r = TrialResult(total_cost=-0.5, success=False, steps=250, interaction_s=5.0,
                            descriptor=[0.5, 0.4 + k * 1e-3])
            t0 = time.perf_counter()
            with e.store.transaction():
                reply = e.complete(Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done",
                                              result=r))
            complete_s.append(time.perf_counter() - t0)
            assert reply.accepted, reply
        res["lease_ms"], res["complete_ms"] = _ms(lease_s), _ms(complete_s)
        e.store.close()
        t0 = time.perf_counter()  # a restart: the rows the first start-up checked are not read again
        e = Engine(Store(tmp / "gplab.db"), ArtifactStore(tmp))
        res["restart_s"] = round(time.perf_counter() - t0, 3)
        assert e.quarantined == [], e.quarantined
        e.store.close()
    res["load_avg"] = {"before": [round(x, 2) for x in load_before], "after": [round(x, 2) for x in os.getloadavg()]}
    print(json.dumps(res, indent=2))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
