"""The worker registry's interface: it returns a lost worker's leases and changes no job itself; the start-up
recovery functions reload the workers as not alive."""

from __future__ import annotations

from pathlib import Path

from orchestrator.server import startup
from orchestrator.server.index import LiveLease, Presence
from orchestrator.server.limits import Limits
from orchestrator.server.registry import WorkerRegistry
from orchestrator.server.store import Store
from tests.helpers.engine import SIM, SIM2


def test_a_lost_worker_s_leases_are_returned_not_requeued(tmp_path: Path) -> None:
    store = Store(tmp_path / "gplab.db")
    reg = WorkerRegistry(store, Limits(), lambda: 5.0, Presence())
    with store.transaction():
        reg.see(SIM, 1.0, "w1")
        reg.see(SIM2, 1.0, "w2")
        reg.worker_alive(SIM.worker_id, "w1")
        leases = {"a": LiveLease(1, "e", SIM.worker_id, 9.0), "b": LiveLease(2, "e", SIM2.worker_id, 9.0),
                  "c": LiveLease(3, "e", SIM.worker_id, 9.0)}
        assert reg.worker_lost(SIM.worker_id, "w2", leases) == [] and reg.ignored_tokens == 1  # not its identity
        assert SIM.worker_id in reg.presence.alive
        assert reg.worker_lost(SIM.worker_id, "w1", leases) == ["a", "c"]
    assert SIM.worker_id not in reg.presence.alive
    assert store.jobs_in_state("queued") == [] and store.jobs_in_state("leased") == []  # no job was touched
    assert {w.id: w.alive for w in store.workers()} == {SIM.worker_id: False, SIM2.worker_id: False}
    store.close()


def test_resume_reloads_the_workers_as_not_alive_with_their_identities(tmp_path: Path) -> None:
    store = Store(tmp_path / "gplab.db")
    with store.transaction():
        store.upsert_worker(SIM.worker_id, SIM.model_dump_json(), True, 1.0, "w1")
        store.upsert_worker("broken", "{not json", True, 1.0)
        presence = startup.resume(store)
    assert presence.descriptors == {SIM.worker_id: SIM} and presence.identities == {SIM.worker_id: "w1"}
    assert presence.alive == set()
    assert [(w.id, w.alive) for w in store.workers()] == [(SIM.worker_id, False)]  # the unreadable row forgotten
    store.close()
