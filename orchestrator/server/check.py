"""``gplab orchestrator --check``: verify the database and the trial files, sweep orphan temporary files.

Where it sits: beside the daemon, on the same data dir, while no orchestrator runs on it (the data
dir's lock says so). It checks SQLite's own integrity, then every finished trial's MCAP file against
the size and sha256 the orchestrator recorded when it committed the trial, every GP-MPC trial's
model artifact against the digest its spec names, and the artifact of every named model and of every
experiment's pin to one (meta-RL) against the digest recorded for it; it removes ``*.tmp`` files, which only a write cut
off before its rename leaves behind, and empties ``incoming/`` after redoing the renames of received
trial files that a crash lost (:func:`recover_incoming`). The daemon does both when it starts.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import ValidationError

from orchestrator.server import codec
from orchestrator.server.artifacts import ArtifactStore
from orchestrator.server.store import Store
from schemas.gpmpc import GPMPCPolicySpec

LOCK_NAME = "orchestrator.lock"


class DataDirBusy(RuntimeError):
    """Another orchestrator (or check) holds the data dir."""


@contextmanager
def data_dir_lock(data_dir: Path) -> Iterator[None]:
    """Hold the data dir's lock (``orchestrator.lock``) for the duration.

    Raises:
        DataDirBusy: another process holds it.
    """
    data_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(data_dir / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DataDirBusy(f"{data_dir} is in use by another orchestrator (or check)") from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        yield
    finally:
        os.close(fd)


@dataclass
class CheckReport:
    """What :func:`check` found."""

    problems: list[str] = field(default_factory=list)
    trials_checked: int = 0
    models_checked: int = 0
    swept: list[Path] = field(default_factory=list)
    recovered: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def lines(self) -> list[str]:
        out = [f"checked the database, {self.trials_checked} trial file(s), {self.models_checked} model file(s)"]
        out += self.recovered
        out += [f"removed orphan temporary file {p}" for p in self.swept]
        out += [f"PROBLEM: {p}" for p in self.problems] or ["no problems"]
        return out


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def recover_incoming(artifacts: ArtifactStore, store: Store) -> tuple[list[str], list[Path]]:
    """Redo the renames a crash lost, then empty ``incoming/``; only while no orchestrator serves.

    A trial file is written and synced under ``incoming/<sha256>-<random>.mcap`` before its completion
    reaches the engine, which renames it into place without a sync and commits the trial with the
    file's size and sha256. If the machine went down before that rename reached the disk, the file is
    still in ``incoming/`` and its trial names it by digest: it is moved into place (its content checked
    first). Every other file there belongs to a completion that was refused or never committed.

    Returns:
        A line per file moved into place, and the files removed.
    """
    files = sorted(p for p in artifacts.incoming.iterdir() if p.is_file())
    moved: list[str] = []
    removed: list[Path] = []
    by_digest: dict[str, list[Path]] = {}
    for p in files:
        by_digest.setdefault(p.name.split("-", 1)[0], []).append(p)
    for digest, candidates in by_digest.items():
        rows = store.db.execute("SELECT experiment_id, idx, mcap_size FROM trials WHERE state='done' AND mcap_sha256=?",
                                (digest,)).fetchall()
        for exp_id, idx, size in rows:
            path = artifacts.trial_path(str(exp_id), int(idx))
            if path.is_file() and path.stat().st_size == size:
                continue
            for cand in list(candidates):
                if cand.stat().st_size == size and sha256_of(cand) == digest:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(cand, path)
                    candidates.remove(cand)
                    moved.append(f"moved the received file of trial {idx} of {exp_id} into place ({cand.name})")
                    break
    for cands in by_digest.values():
        for p in cands:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                removed.append(p)
    if moved or removed:
        os.sync()  # the moves and removals are durable before anything new is served (start-up only)
    return moved, removed


def check(data_dir: Path, sweep: bool = True) -> CheckReport:
    """Verify ``data_dir`` (see the module docstring); the caller holds the data dir's lock."""
    rep = CheckReport()
    artifacts = ArtifactStore(data_dir)
    if sweep:
        rep.swept = artifacts.sweep_temporary()
    store = Store(data_dir / "gplab.db")
    try:
        if sweep:
            rep.recovered, removed = recover_incoming(artifacts, store)
            rep.swept += removed
        result = store.db.execute("PRAGMA integrity_check").fetchone()
        if result is None or result[0] != "ok":
            rep.problems.append(f"SQLite integrity check: {result[0] if result else 'no answer'}")
        for exp in store.experiments():
            for t in store.trials(exp.id):
                if t.state == "done" and t.mcap_size is not None:
                    rep.trials_checked += 1
                    _check_file(rep, artifacts.trial_path(exp.id, t.idx), t.mcap_size, t.mcap_sha256,
                                f"trial {t.idx} of {exp.id}")
                try:
                    policy = codec.trial_spec(t).policy
                except ValidationError:
                    rep.problems.append(f"trial {t.idx} of {exp.id}: its spec cannot be read")
                    continue
                if isinstance(policy, GPMPCPolicySpec) and t.state == "done":
                    rep.models_checked += 1
                    ref = policy.model
                    _check_file(rep, artifacts.model_path(exp.id, ref.iteration), ref.size, ref.sha256,
                                f"model of iteration {ref.iteration} of {exp.id} (trial {t.idx})")
            pin = store.pin(exp.id)
            if pin is not None:
                rep.models_checked += 1
                _check_file(rep, artifacts.model_path(pin.source_experiment, pin.iteration), pin.size, pin.sha256,
                            f"model {pin.name!r} that {exp.id} starts from")
        for m in store.named_models():
            if m.iteration is not None and m.size is not None:
                rep.models_checked += 1
                _check_file(rep, artifacts.model_path(m.experiment_id, m.iteration), m.size, m.sha256,
                            f"named model {m.name!r} (iteration {m.iteration} of {m.experiment_id})")
    finally:
        store.close()
    return rep


def _check_file(rep: CheckReport, path: Path, size: int, digest: str | None, what: str) -> None:
    if not path.is_file():
        rep.problems.append(f"{what}: {path} is missing")
        return
    if path.stat().st_size != size:
        rep.problems.append(f"{what}: {path} has {path.stat().st_size} bytes, {size} were committed")
    elif digest is not None and sha256_of(path) != digest:
        rep.problems.append(f"{what}: {path} does not have the sha256 committed for it")
