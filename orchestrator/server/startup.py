"""The engine at start-up: quarantine what cannot be read, give live leases a grace period, reload workers.

Where it sits: :class:`~orchestrator.server.engine.Engine` runs these once, in one transaction, before it
builds its index (the daemon's restart after a crash or an upgrade). An experiment whose stored rows no
longer validate is set aside (``quarantined``, with the reason) so that the rest of the lab starts; leases
that were live get ``restart_grace_s`` to be renewed by workers that survived the restart; worker rows are
reloaded as not alive (their liveliness tokens bring them back).
"""

from __future__ import annotations

from collections.abc import Callable

from pydantic import ValidationError

from orchestrator.server.index import Presence
from orchestrator.server.queries import Queries
from orchestrator.server.store import Store
from schemas.messages import WorkerDescriptor


class StartUp:
    """The engine's start-up steps (a mixin of the engine)."""

    store: Store
    queries: Queries
    presence: Presence
    clock: Callable[[], float]

    def _quarantine_unreadable(self) -> list[tuple[str, str]]:
        """Set aside every running experiment whose stored rows no longer validate (a damaged or hand-edited
        database): state ``quarantined`` with the reason, its open jobs cancelled; the rest of the lab starts.

        Returns:
            ``(experiment id, reason)`` of each one quarantined.
        """
        out = []
        for row in self.store.experiments("running"):
            why = self.queries.unreadable(row.id)
            if why is None:
                continue
            now = self.clock()
            for job in self.store.jobs_of(row.id, ("queued", "leased")):
                self.store.finish_job(job.id, "cancelled", now, "experiment quarantined")
            reason = f"quarantined at start-up, its stored rows cannot be read: {why}"
            self.store.finish_experiment(row.id, "quarantined", reason, now)
            out.append((row.id, reason))
        return out

    def _resume(self, grace_s: float) -> None:
        """Give leases that were live when the orchestrator stopped a fresh deadline; no worker is alive yet."""
        deadline = self.clock() + grace_s
        for job in self.store.jobs_in_state("leased"):
            self.store.renew_job(job.id, deadline)
        for row in self.store.workers():
            try:
                self.presence.descriptors[row.id] = WorkerDescriptor.model_validate_json(row.descriptor)
            except ValidationError:  # an unreadable worker row: forget it (the worker registers again)
                self.store.delete_worker(row.id)
                continue
            if row.identity is not None:
                self.presence.identities[row.id] = row.identity
            self.store.set_worker_alive(row.id, False, row.last_seen)
