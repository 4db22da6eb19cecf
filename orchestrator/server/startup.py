"""Start-up recovery: quarantine what cannot be read, give live leases a grace period, reload the workers.

Where it sits: the :class:`~orchestrator.server.engine.Engine` runs these functions once, in one
transaction, before it builds its index (the daemon's restart after a crash or an upgrade). An
experiment whose stored rows no longer validate is set aside (:func:`quarantine_unreadable`: state
``quarantined``, with the reason) so that the rest of the lab starts; leases that were live get
``restart_grace_s`` to be renewed by workers that survived the restart, and the worker rows are
reloaded as not alive, their liveliness tokens bringing them back (:func:`resume`).
"""

from __future__ import annotations

from collections.abc import Callable

from pydantic import ValidationError

from orchestrator.server import codec
from orchestrator.server.index import Presence
from orchestrator.server.queries import Queries
from orchestrator.server.store import Store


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
    for row in store.experiments("running"):
        why = queries.unreadable(row.id)
        if why is None:
            continue
        now = clock()
        for job in store.jobs_of(row.id, ("queued", "leased")):
            store.finish_job(job.id, "cancelled", now, "experiment quarantined")
        reason = f"quarantined at start-up, its stored rows cannot be read: {why}"
        store.finish_experiment(row.id, "quarantined", reason, now)
        out.append((row.id, reason))
    return out


def resume(store: Store, now: float, grace_s: float) -> Presence:
    """Give leases that were live when the orchestrator stopped a fresh deadline, ``grace_s`` from ``now``;
    returns the workers the store knows, none alive yet (an unreadable worker row is forgotten: the worker
    registers again at its next lease)."""
    deadline = now + grace_s
    for job in store.jobs_in_state("leased"):
        store.renew_job(job.id, deadline)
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
