"""The chaos soak's checks (:mod:`chaos`): requeue latencies after each SIGSTOP and what held the orchestrator
meanwhile, the most faults at once, percentiles against a target, the oversize bursts' answers (apart: those sent
while the orchestrator was down or starting), and the checks on the stopped orchestrator's data dir (every
experiment done, nothing lost or counted twice, ``--check`` clean).
"""

from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
#: Answers an oversize request sent while the orchestrator is up may get: a refusal with one of these codes.
#: Not ``unavailable``: the client says that when nothing answered at all, i.e. no orchestrator was serving.
OVERSIZE_CODES = frozenset({"invalid", "too_large", "busy", "storage_full"})
#: What the orchestrator's requeue says of a lease whose deadline was the restart grace (the lease was live
#: across a restart and its worker never came back: :meth:`orchestrator.server.engine.Engine.expire_leases`).
RESTART_GRACE = "since the orchestrator restarted"


def requeue_latencies(stops: list[tuple[float, float, str]], requeued: list[tuple[float, str]],
                      blocked: list[tuple[float, float, str]]
                      ) -> tuple[list[tuple[float, list[str]]], dict[str, int]]:
    """Per SIGSTOP of a busy worker: seconds to the first requeue of a lease of that worker while it was
    stopped (up to 1 s after its SIGCONT), and what held the orchestrator at some moment in between
    (``blocked``: ``restart``, killed and not yet answering again; ``disk_full``; none: ``[]``); a requeue that
    says the restart grace ran out counts as ``restart`` too (the lease was live across a restart). Also the
    stops with no requeue in that window, by whether a restart overlapped them (``restart``: the grace outlived
    the stop and the resumed worker renewed; ``none``: the worker had finished its trial between the status read
    and the SIGSTOP)."""
    out: list[tuple[float, list[str]]] = []
    missed = {"restart": 0, "none": 0}
    for t, until, wid in stops:
        after = [(r, msg) for r, msg in requeued if t <= r <= until + 1.0 and wid in msg]
        if not after:
            missed["restart" if any(k <= until and back >= t for k, back, kind in blocked
                                    if kind == "restart") else "none"] += 1
            continue
        r, msg = min(after)
        held = {kind for k, back, kind in blocked if k <= r and back >= t} | ({"restart"} if RESTART_GRACE in msg
                                                                             else set())
        out.append((r - t, sorted(held)))
    return out, missed


def most_at_once(faults: list[dict[str, Any]]) -> int:
    """The most faults in effect at one moment."""
    edges = sorted([(f["t"], 1) for f in faults] + [(f["t"] + f["hold_s"], -1) for f in faults])
    now = most = 0
    for _, d in edges:
        now += d
        most = max(most, now)
    return most


def percentiles(xs: list[float], target: float, missed: int = 0) -> dict[str, Any]:
    """p50, p99 and max of ``xs`` against a p99 ``target``; ``missed`` more samples count as beyond any figure
    (stops not requeued before their SIGCONT + 1 s: a percentile that falls on one reads ``None``, and misses)."""
    xs = sorted(xs) + [float("inf")] * missed
    p50 = xs[len(xs) // 2] if xs else None
    p99 = xs[min(len(xs) - 1, int(len(xs) * 0.99))] if xs else None
    top = xs[-1] if xs else None

    def shown(v: float | None) -> float | None:
        return round(v, 3) if v is not None and v != float("inf") else None

    return {"n": len(xs), "not_requeued_in_window": missed, "p50": shown(p50), "p99": shown(p99),
            "max": shown(top), "target_p99": target, "met": p99 is None or p99 <= target}


def oversize_figures(answers: list[dict[str, Any]], blocked: list[tuple[float, float, str]]) -> dict[str, Any]:
    """The oversize requests' answers by label and code: those sent while the orchestrator was up, and apart those
    that overlapped a restart (killed until it answered again: nothing served them, which says nothing of the
    message). ``all_refused``: each request sent while it was up got a clear refusal (a code of
    :data:`OVERSIZE_CODES`)."""
    def down(a: dict[str, Any]) -> bool:
        return any(k <= a["t"] + a["s"] and back >= a["t"] for k, back, kind in blocked if kind == "restart")

    by: dict[str, dict[str, dict[str, int]]] = {"orchestrator_up": {}, "during_a_restart": {}}
    for a in answers:
        codes = by["during_a_restart" if down(a) else "orchestrator_up"].setdefault(a["label"], {})
        codes[a["code"]] = codes.get(a["code"], 0) + 1
    up = [a for a in answers if not down(a)]
    secs = sorted(a["s"] for a in up)
    return {"requests": len(answers), "requests_while_up": len(up), "answers": by,
            "answer_s_while_up": {"p50": secs[len(secs) // 2], "max": secs[-1]} if secs else None,
            "all_refused": all(a["code"] in OVERSIZE_CODES for a in up)}


def verify(data: Path, budgets: dict[str, int]) -> dict[str, Any]:
    """The checks on the stopped orchestrator's data dir."""
    check = subprocess.run([sys.executable, "-m", "orchestrator", "orchestrator", "--check", "--data-dir", str(data)],
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
    db = sqlite3.connect(str(data / "gplab.db"))
    try:
        exps = {r[0]: (r[1], r[2]) for r in db.execute("SELECT id, name, state FROM experiments")}
        lost, by_exp = 0, {}
        for exp_id, (name, state) in exps.items():
            done = db.execute("SELECT COUNT(*) FROM trials WHERE experiment_id=? AND state='done'",
                              (exp_id,)).fetchone()[0]
            by_exp[name] = {"state": state, "trials_done": done, "budget": budgets.get(name)}
            lost += max(0, budgets.get(name, 0) - done)
        twice = db.execute("SELECT COUNT(*) FROM (SELECT experiment_id, trial_idx FROM jobs WHERE kind='rollout'"
                           " AND state='done' GROUP BY experiment_id, trial_idx HAVING COUNT(*) > 1)").fetchone()[0]
        unhashed = db.execute("SELECT COUNT(*) FROM trials WHERE state='done' AND mcap_sha256 IS NULL").fetchone()[0]
    finally:
        db.close()
    return {"experiments": by_exp, "all_done": all(v["state"] == "done" for v in by_exp.values()),
            "trials_lost": lost, "trials_counted_twice": twice, "trials_without_a_recorded_hash": unhashed,
            "files_check_exit_code": check.returncode, "files_check": check.stdout.strip().splitlines()[-3:]}
