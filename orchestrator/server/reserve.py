"""The data disk's reserve: a file of space held back so that a requeue still commits when the disk is full.

Where it sits: the daemon (:mod:`orchestrator.server.daemon`) holds it from start-up. SQLite appends every
commit to its write-ahead log, so on a full disk even a small update cannot commit. When the transaction
that requeues overdue leases (step 3 of the loop: a worker that stopped renewing) fails for a full disk,
the daemon releases the reserve and commits the requeue in the space it frees, so a stopped worker's job
goes back to the queue at its lease's deadline, not when someone frees space. While the disk is full
nothing new is submitted or leased and no trial or model file is written, so the reserve goes to requeues,
renewals and completions whose file was received before; while it is not held the daemon looks for space
every 0.1 s and holds it again as soon as there is room (a disk that fills again a moment after it freed
then finds it held), before it resumes leasing. A restart on a full disk commits its start-up in the
reserve's space, or, with the reserve already spent, waits for space.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

#: The space held back (1 MiB: some hundreds of small commits).
RESERVE_BYTES = 1 << 20


class SpaceReserve:
    """A file of ``size`` bytes at ``path``, written and synced (a sparse file would hold no space).

    Args:
        path: Where the reserve lives (in the data dir, on the database's file system).
        size: Its size in bytes.
    """

    def __init__(self, path: Path, size: int = RESERVE_BYTES) -> None:
        if size <= 0:
            raise ValueError(f"size: the reserve must be at least one byte, got {size}")
        self.path = path
        self.size = size

    @property
    def held(self) -> bool:
        """Whether the reserve is on disk, whole."""
        try:
            return self.path.stat().st_size == self.size
        except OSError:
            return False

    def hold(self) -> bool:
        """Write the reserve if it is not held; returns whether it is held now (``False``: no space for it)."""
        if self.held:
            return True
        try:
            with open(self.path, "wb") as f:
                f.write(b"\0" * self.size)
                f.flush()
                os.fsync(f.fileno())
            return True
        except OSError:
            with contextlib.suppress(OSError):
                self.path.unlink()
            return False

    def release(self) -> bool:
        """Free the reserve's space; returns whether there was any to free."""
        try:
            self.path.unlink()
            return True
        except FileNotFoundError:
            return False
