"""Artifact store: trial MCAP files and model artifacts under ``<data-dir>/experiments/<id>/``.

Step 4 of the loop: the worker's completion carries the MCAP bytes; the engine writes them to
``trials/<n>.mcap`` *before* it commits the trial, so a committed trial always has its file. Step 5:
a learner's proposal may carry a model artifact (GP-MPC's GP, safetensors); the engine writes it to
``models/<iteration>.safetensors`` before it commits the proposal, and workers fetch it through
``orch/model-data``. Every file is written the same durable way (temporary file, fsync, atomic
rename, fsync of the folder). Names are built only from validated ids and integers.

Group commit. With :attr:`ArtifactStore.grouped` (the daemon sets it) a write only *stages* its
temporary file; :meth:`ArtifactStore.publish`, which the daemon calls once per burst just before the
SQLite commit, renames every staged file into place and makes them all durable with one
``syncfs(2)`` of the data dir's file system (where the C library has it; else one fsync per file and
one per folder), so the files of a burst of completions cost one sync instead of two per file
(measured on this machine's ext4: 0.32 ms for two 20 kB files against 0.65 ms). The rename comes
before the sync: a crash between them can leave a complete-looking name whose bytes were never
synced, but no committed row points at it (the commit waits for the sync), and the trial's retry
replaces it. A request that fails after staging discards its files (:meth:`ArtifactStore.mark` /
:meth:`ArtifactStore.discard`); a failed sync removes every file of the burst.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import hashlib
import os
import secrets
import sqlite3
from dataclasses import dataclass
from pathlib import Path

from schemas.base import check_name
from schemas.errors import NotFoundError, TooLargeError
from schemas.gpmpc import MAX_MODEL_BYTES
from schemas.messages import MAX_ARTIFACT_BYTES


@dataclass
class Incoming:
    """A trial file written and synced under ``incoming/`` before the engine saw its completion."""

    path: Path
    size: int
    sha256: str
    adopted: bool = False  # moved to its trial's path by :meth:`ArtifactStore.adopt_trial`


class ArtifactStore:
    """The files of every experiment under ``<data_dir>/experiments``.

    Args:
        data_dir: The orchestrator's data dir.
        max_bytes: Bound of one trial file.
        max_model_bytes: Bound of one model artifact.
    """

    def __init__(self, data_dir: Path, max_bytes: int = MAX_ARTIFACT_BYTES,
                 max_model_bytes: int = MAX_MODEL_BYTES) -> None:
        self.root = data_dir / "experiments"
        self.root.mkdir(parents=True, exist_ok=True)
        #: Trial files received ahead of their completion's turn at the engine (see :meth:`receive`).
        self.incoming = data_dir / "incoming"
        self.incoming.mkdir(parents=True, exist_ok=True)
        self.max_bytes = max_bytes
        self.max_model_bytes = max_model_bytes
        #: Stage writes until :meth:`publish` (the daemon's group commit); ``False``: every write is durable at once.
        self.grouped = False
        self._staged: list[tuple[int, Path, Path]] = []  # (open fd, temporary file, final path)
        #: Publish a burst with one ``syncfs`` (where the C library has it) instead of a fsync per file and folder.
        self.use_syncfs = True

    # ------------------------------------------------------------------ group commit
    def mark(self) -> int:
        """The current end of the staged writes (for :meth:`discard`)."""
        return len(self._staged)

    def discard(self, mark: int = 0) -> None:
        """Drop the writes staged after ``mark``: their temporary files go (an adopted file goes from its place)."""
        for fd, tmp, path in self._staged[mark:]:
            if fd < 0:  # adopted: already at its final name, which no committed row names
                with contextlib.suppress(OSError):
                    path.unlink()
                continue
            with contextlib.suppress(OSError):
                os.close(fd)
            with contextlib.suppress(OSError):
                tmp.unlink()
        del self._staged[mark:]

    # ------------------------------------------------------------------ files received ahead
    def receive(self, blobs: list[bytes]) -> list[Incoming]:
        """Write trial files as their completions arrive, off the engine thread: each under
        ``incoming/<sha256>-<random>.mcap``, all made durable by one sync before this returns.

        The engine then only renames a file into place (:meth:`adopt_trial`) in the burst that commits
        its trial; that rename need not be synced before the commit, because a lost one is redone at the
        next start from the sha256 the commit recorded (``check.recover_incoming``).

        Raises:
            TooLargeError: a file exceeds :attr:`max_bytes` (nothing is written).
            OSError: a write or the sync failed (a full disk); nothing is left behind.
        """
        for data in blobs:
            if len(data) > self.max_bytes:
                raise TooLargeError(f"trial artifact of {len(data)} bytes exceeds the bound of {self.max_bytes}")
        out: list[Incoming] = []
        fds: list[int] = []
        try:
            for data in blobs:
                digest = hashlib.sha256(data).hexdigest()
                path = self.incoming / f"{digest}-{secrets.token_hex(4)}.mcap"
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
                fds.append(fd)
                out.append(Incoming(path, len(data), digest))
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view):]
            if self.use_syncfs and _SYNCFS is not None:
                _syncfs(self.incoming)
            else:
                for fd in fds:
                    os.fsync(fd)
                _fsync_dir(self.incoming)
        except BaseException:
            for inc in out:
                with contextlib.suppress(OSError):
                    inc.path.unlink()
            raise
        finally:
            for fd in fds:
                with contextlib.suppress(OSError):
                    os.close(fd)
        return out

    def adopt_trial(self, experiment_id: str, index: int, incoming: Incoming) -> Path:
        """Move a received file to its trial's path (a rename, no sync: see :meth:`receive`).

        Staged like a write: a rollback of the burst (:meth:`discard`) removes it again.
        """
        path = self.trial_path(experiment_id, index)
        path.parent.mkdir(parents=True, exist_ok=True)
        os.replace(incoming.path, path)
        incoming.adopted = True
        if self.grouped:
            self._staged.append((-1, incoming.path, path))
        return path

    def publish(self) -> int:
        """Make every staged write durable: sync the files, rename them into place, sync the folders.

        Files adopted from ``incoming/`` are in place already and were synced when they arrived.

        Returns:
            The number of files published (adopted ones included).

        Raises:
            OSError: a sync or rename failed (a full disk); every file of the burst is removed.
        """
        everything, self._staged = self._staged, []
        staged = [s for s in everything if s[0] >= 0]
        try:
            if staged and self.use_syncfs and _SYNCFS is not None:
                self._publish_syncfs(staged)
            elif staged:
                self._publish_fsync(staged)
        except BaseException:
            for fd, _, path in everything:
                if fd < 0:
                    with contextlib.suppress(OSError):
                        path.unlink()
            raise
        return len(everything)

    def _publish_fsync(self, staged: list[tuple[int, Path, Path]]) -> None:
        try:
            for fd, _, _ in staged:
                os.fsync(fd)
        except BaseException:
            self._staged = staged
            self.discard()
            raise
        for fd, _, _ in staged:
            os.close(fd)
        folders = []
        for _, tmp, path in staged:
            os.replace(tmp, path)
            if path.parent not in folders:
                folders.append(path.parent)
        for folder in folders:
            _fsync_dir(folder)

    def _publish_syncfs(self, staged: list[tuple[int, Path, Path]]) -> None:
        for fd, _, _ in staged:
            os.close(fd)
        placed: list[Path] = []
        try:
            for _, tmp, path in staged:
                os.replace(tmp, path)
                placed.append(path)
            _syncfs(self.root)
        except BaseException:
            for _, tmp, _ in staged:
                with contextlib.suppress(OSError):
                    tmp.unlink()
            for path in placed:
                with contextlib.suppress(OSError):
                    path.unlink()
            raise

    def experiment_dir(self, experiment_id: str) -> Path:
        return self.root / check_name(experiment_id, "experiment id")

    def trial_path(self, experiment_id: str, index: int) -> Path:
        if index < 0:
            raise ValueError(f"trial index must be >= 0, got {index}")
        return self.experiment_dir(experiment_id) / "trials" / f"{index:05d}.mcap"

    def model_path(self, experiment_id: str, iteration: int) -> Path:
        if iteration < 0:
            raise ValueError(f"iteration must be >= 0, got {iteration}")
        return self.experiment_dir(experiment_id) / "models" / f"{iteration:05d}.safetensors"

    def write_trial(self, experiment_id: str, index: int, data: bytes) -> Path:
        """Durably write one trial file; returns its path."""
        if len(data) > self.max_bytes:
            raise TooLargeError(f"trial artifact of {len(data)} bytes exceeds the bound of {self.max_bytes}")
        return self._write(self.trial_path(experiment_id, index), data)

    def read_trial(self, experiment_id: str, index: int) -> bytes:
        try:
            return self.trial_path(experiment_id, index).read_bytes()
        except FileNotFoundError:
            raise NotFoundError(f"no recorded data for trial {index} of {experiment_id}") from None

    def write_model(self, experiment_id: str, iteration: int, data: bytes) -> Path:
        """Durably write the model artifact of one learn iteration; returns its path."""
        if len(data) > self.max_model_bytes:
            raise TooLargeError(f"model artifact of {len(data)} bytes exceeds the bound of {self.max_model_bytes}")
        return self._write(self.model_path(experiment_id, iteration), data)

    def _write(self, path: Path, data: bytes) -> Path:
        if not self.grouped:
            return _write_durably(path, data)
        tmp, fd = _write_temporary(path, data)
        self._staged.append((fd, tmp, path))
        return path

    def has_space(self, min_free: int = 1 << 20) -> bool:
        """Whether writing works again: ``min_free`` bytes free and a small probe file written and synced."""
        try:
            st = os.statvfs(self.root)
            if st.f_bavail * st.f_frsize < min_free:
                return False
            probe = self.root / ".space-probe.tmp"
            _write_durably(probe, b"\0" * 65536)
            probe.unlink()
            return True
        except OSError:
            return False

    def sweep_temporary(self) -> list[Path]:
        """Remove every ``*.tmp`` file (a write cut off before its rename); returns what was removed.

        Only while no write is under way: at start-up, or by ``gplab orchestrator --check``.
        """
        removed = []
        for tmp in sorted([*self.root.glob("*.tmp"), *self.root.glob("*/*/*.tmp")]):
            try:
                tmp.unlink()
                removed.append(tmp)
            except FileNotFoundError:
                pass
        return removed

    def read_model(self, experiment_id: str, iteration: int) -> bytes:
        try:
            return self.model_path(experiment_id, iteration).read_bytes()
        except FileNotFoundError:
            raise NotFoundError(f"no model artifact of iteration {iteration} of {experiment_id}") from None


def disk_full(e: BaseException) -> bool:
    """Whether an error means the disk (or the quota) is full: ``ENOSPC``/``EDQUOT``, or SQLite's ``SQLITE_FULL``."""
    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    return isinstance(e, sqlite3.OperationalError) and "disk is full" in str(e)


def _write_temporary(path: Path, data: bytes) -> tuple[Path, int]:
    """Write ``data`` to a temporary file beside ``path``; returns it and its still open descriptor.

    A failed write (a full disk) removes its temporary file: it leaves nothing behind.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return tmp, fd


def _find_syncfs() -> object | None:
    try:
        return getattr(ctypes.CDLL(None, use_errno=True), "syncfs", None)
    except OSError:
        return None


_SYNCFS = _find_syncfs()


def _syncfs(folder: Path) -> None:
    """Write back every dirty file and the journal of the file system holding ``folder`` (``syncfs(2)``)."""
    dfd = os.open(folder, os.O_RDONLY)
    try:
        if _SYNCFS(dfd) != 0:  # type: ignore[operator]
            err = ctypes.get_errno()
            raise OSError(err, f"syncfs of {folder}: {os.strerror(err)}")
    finally:
        os.close(dfd)


def _fsync_dir(folder: Path) -> None:
    dfd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def _write_durably(path: Path, data: bytes) -> Path:
    """Write ``data`` to a temporary file beside ``path``, fsync it, rename it over ``path``, fsync the folder.

    A failed write (a full disk) removes its temporary file: it leaves nothing behind.
    """
    tmp, fd = _write_temporary(path, data)
    try:
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    os.close(fd)
    os.replace(tmp, path)
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)
    return path
