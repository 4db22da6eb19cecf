"""The chaos soak's checks (:mod:`chaos`): requeue latencies after each SIGSTOP and what held the orchestrator
meanwhile, the most faults at once, percentiles against a target, the oversize bursts' answers, and the checks on
the stopped orchestrator's data dir (every experiment done, nothing lost or counted twice, ``--check`` clean).
"""

from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
#: Answers an oversize request may get: a refusal with one of these codes (or a timeout, counted apart).
OVERSIZE_CODES = frozenset({"invalid", "too_large", "busy", "unavailable", "storage_full"})


def requeue_latencies(stops: list[tuple[float, float, str]], requeued: list[tuple[float, str]],
                      blocked: list[tuple[float, float, str]]) -> tuple[list[tuple[float, list[str]]], int]:
    """Per SIGSTOP of a busy worker: seconds to the first requeue of a lease of that worker while it was
    stopped (up to 1 s after its SIGCONT), and what held the orchestrator at some moment in between
    (``blocked``: ``restart``, killed and not yet restarted; ``disk_full``; none: ``[]``). Also the number of
    stops with no requeue in that window (the worker had finished its trial between the status read and the SIGSTOP)."""
    out, none = [], 0
    for t, until, wid in stops:
        after = [r for r, msg in requeued if t <= r <= until + 1.0 and wid in msg]
        if not after:
            none += 1
            continue
        r = min(after)
        out.append((r - t, sorted({kind for k, back, kind in blocked if k <= r and back >= t})))
    return out, none


def most_at_once(faults: list[dict[str, Any]]) -> int:
    """The most faults in effect at one moment."""
    edges = sorted([(f["t"], 1) for f in faults] + [(f["t"] + f["hold_s"], -1) for f in faults])
    now = most = 0
    for _, d in edges:
        now += d
        most = max(most, now)
    return most


def percentiles(xs: list[float], target: float) -> dict[str, Any]:
    xs = sorted(xs)
    p99 = xs[min(len(xs) - 1, int(len(xs) * 0.99))] if xs else None
    return {"n": len(xs), "p50": round(xs[len(xs) // 2], 3) if xs else None,
            "p99": round(p99, 3) if p99 is not None else None, "max": round(xs[-1], 3) if xs else None,
            "target_p99": target, "met": p99 is None or p99 <= target}


def oversize_figures(answers: list[dict[str, Any]]) -> dict[str, Any]:
    """The oversize requests' answers by label and code; ``all_refused``: each got a clear refusal in time."""
    by: dict[str, dict[str, int]] = {}
    for a in answers:
        by.setdefault(a["label"], {}).setdefault(a["code"], 0)
        by[a["label"]][a["code"]] += 1
    secs = sorted(a["s"] for a in answers)
    return {"requests": len(answers), "answers": by,
            "answer_s": {"p50": secs[len(secs) // 2], "max": secs[-1]} if secs else None,
            "all_refused": all(a["code"] in OVERSIZE_CODES for a in answers)}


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
