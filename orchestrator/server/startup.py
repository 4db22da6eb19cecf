"""Start-up recovery: quarantine what cannot be read, keep the live leases' deadlines, reload the workers.

Where it sits: the :class:`~orchestrator.server.engine.Engine` runs these functions once, in one
transaction, before it builds its index (the daemon's restart after a crash or an upgrade). An
experiment whose stored rows no longer validate is set aside (:func:`quarantine_unreadable`: state
``quarantined``, with the reason) so that the rest of the lab starts; the rows a check read under the same
contract and that cannot change since (final trials, stored proposals) are not read again
(:func:`checked_rows`), so a start-up on 10^5 trials reads only what came after; the worker rows are reloaded as
not alive, their liveliness tokens bringing them back (:func:`resume`).

Leases (:func:`lease_deadlines`). Each lease's deadline is stored on the host's monotonic clock, which
no step of the wall clock moves and which goes on across a restart of the process (not of the host: the
store keeps the boot it counts from). A restart does not start every TTL afresh: a lease whose worker had
stopped renewing before the orchestrator stopped (its last renewal more than :data:`SILENT_RENEWALS`
renewal periods behind the lab's freshest) keeps its deadline, and is requeued at once if that has
passed while the orchestrator was down; a lease that was being renewed to the end gets at least
``restart_grace_s`` from now, for its worker to reconnect and renew (its renewals failed while the
orchestrator was away). After a reboot, or for a lease stored before version 6, every lease gets the
grace, as before.
"""

from __future__ import annotations

import hashlib
import json
import uuid
from collections.abc import Callable
from pathlib import Path

from pydantic import ValidationError

from orchestrator.server import codec
from orchestrator.server.index import Presence
from orchestrator.server.queries import Queries
from orchestrator.server.store import Store
from schemas.messages import Proposal, TrialResult
from schemas.specs import TrialSpec

#: Meta key prefix of the rows of an experiment the start-up check has read (``<prefix><experiment id>``).
CHECKED_KEY = "rows_checked:"


def contract_fingerprint() -> str:
    """A hash of the JSON schemas of the stored rows' models (trial spec and result, proposal): it changes with
    the contract, so an upgrade checks every row again."""
    schemas = [m.model_json_schema() for m in (TrialSpec, TrialResult, Proposal)]
    return hashlib.sha256(json.dumps(schemas, sort_keys=True).encode()).hexdigest()[:16]


def checked_rows(store: Store, exp_id: str, contract: str) -> tuple[int, int]:
    """``(first trial, first iteration)`` the start-up check has not read yet under ``contract``: the trials
    below the first one open at the last check (final, so their rows no longer change) and the proposals then
    stored (never rewritten); ``(0, 0)`` after an upgrade or for a mark that does not parse."""
    try:
        mark = json.loads(store.meta(CHECKED_KEY + exp_id) or "{}")
        if mark.get("contract") == contract:
            return max(0, int(mark["trial"])), max(0, int(mark["iteration"]))
    except (ValueError, KeyError, TypeError, AttributeError):
        pass
    return 0, 0


def quarantine_unreadable(store: Store, queries: Queries, clock: Callable[[], float]) -> list[tuple[str, str]]:
    """Set aside every running experiment whose stored rows no longer validate (a damaged or hand-edited
    database): state ``quarantined`` with the reason, its open jobs cancelled; the rest of the lab starts.

    Args:
        store: The database, in the caller's transaction.
        queries: Its reads (which say why an experiment's rows cannot be read).
        clock: Wall-clock seconds (the time recorded as each quarantine's).

    Returns:
        ``(experiment id, reason)`` of each one quarantined.
    """
    out = []
    contract = contract_fingerprint()
    for row in store.experiments("running"):
        since_trial, since_iteration = checked_rows(store, row.id, contract)
        why = queries.unreadable(row.id, since_trial, since_iteration)
        if why is None:
            first_open = store.first_open_trial(row.id)
            mark = {"contract": contract, "iteration": store.next_proposal_iteration(row.id),
                    "trial": store.trial_count(row.id) if first_open is None else first_open}
            store.set_meta(CHECKED_KEY + row.id, json.dumps(mark))
            continue
        now = clock()
        for job in store.jobs_of(row.id, ("queued", "leased")):
            store.finish_job(job.id, "cancelled", now, "experiment quarantined")
        reason = f"quarantined at start-up, its stored rows cannot be read: {why}"
        store.finish_experiment(row.id, "quarantined", reason, now)
        out.append((row.id, reason))
    return out


#: How many renewal periods (a third of the TTL each: workers renew at ``ttl / 3``) a lease's last renewal
#: may lag the lab's freshest one before a restart takes its worker for stopped.
SILENT_RENEWALS = 2.0

#: Where Linux names the current boot (the monotonic clock counts from it).
BOOT_ID = Path("/proc/sys/kernel/random/boot_id")


def boot_id() -> str:
    """The host's boot id (Linux), or a fresh random id where there is none (then a restart gives every
    lease the grace: monotonic deadlines of another process cannot be compared)."""
    try:
        return BOOT_ID.read_text(encoding="ascii").strip() or uuid.uuid4().hex
    except OSError:
        return uuid.uuid4().hex


def lease_deadlines(store: Store, boot: str, wall: float, mono: float, ttl_s: float,
                    grace_s: float) -> dict[str, float]:
    """The monotonic deadline of each lease that was live when the orchestrator stopped (module docstring).

    Args:
        store: The database, in the caller's transaction (the wall-clock deadlines people read are updated,
            and ``meta.boot_id`` set to ``boot``).
        boot: This host's boot id (:func:`boot_id`): stored deadlines count only on the boot they were taken on.
        wall: Wall-clock seconds now.
        mono: Monotonic seconds now.
        ttl_s: The lease TTL (workers renew every third of it).
        grace_s: What a lease that was being renewed gets at least, from now.

    Returns:
        Lease id -> monotonic deadline, for the index (:meth:`orchestrator.server.ledger.Ledger.rebuild_index`).
    """
    same_boot = store.meta("boot_id") == boot
    store.set_meta("boot_id", boot)
    leased = store.jobs_in_state("leased")
    stored = [j.mono_deadline for j in leased if j.mono_deadline is not None]
    freshest = max(stored, default=0.0)
    out: dict[str, float] = {}
    for job in leased:
        if job.lease_id is None:
            continue
        kept = job.mono_deadline if same_boot else None
        if kept is None:
            deadline = mono + grace_s
        elif freshest - kept > SILENT_RENEWALS * ttl_s / 3:
            deadline = kept  # it had stopped renewing before the orchestrator stopped: no grace
        else:
            deadline = max(kept, mono + grace_s)
        out[job.lease_id] = deadline
        store.renew_job(job.id, wall + (deadline - mono), deadline)
    return out


def resume(store: Store) -> Presence:
    """The workers the store knows, none alive yet (an unreadable worker row is forgotten: the worker
    registers again at its next lease)."""
    presence = Presence()
    for row in store.workers():
        try:
            presence.descriptors[row.id] = codec.descriptor(row)
        except ValidationError:
            store.delete_worker(row.id)
            continue
        if row.identity is not None:
            presence.identities[row.id] = row.identity
        store.set_worker_alive(row.id, False, row.last_seen)
    return presence
