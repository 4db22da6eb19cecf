"""What the damage benchmark (:mod:`benchmarks.damage_biped`) samples beside its runs: which sim workers are
busy, a process's CPU time, the machine's load.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.damage_metrics import busy_fraction


class BusySampler:
    """``lab.workers()`` every second on a daemon thread: which sim workers are busy."""

    def __init__(self, lab: Any, prefix: str = "bench-biped-") -> None:
        self.lab, self.prefix, self.samples = lab, prefix, []  # type: ignore[var-annotated]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(1.0):
            try:
                ws = self.lab.workers()
            except Exception:
                continue
            self.samples.append({w.descriptor.worker_id: bool(w.busy) for w in ws
                                 if w.alive and w.descriptor.worker_id.startswith(self.prefix)})

    def stop(self) -> dict[str, float]:
        self._stop.set()
        self._thread.join(timeout=5.0)
        return busy_fraction(self.samples)


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class LoadSampler:
    """``os.getloadavg()`` every 10 s on a daemon thread."""

    def __init__(self) -> None:
        self.samples = [os.getloadavg()]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(10.0):
            self.samples.append(os.getloadavg())

    def summary(self) -> dict[str, Any]:
        one = [s[0] for s in [*self.samples, os.getloadavg()]]
        return {"load1_mean": round(float(np.mean(one)), 2), "load1_min": round(min(one), 2),
                "load1_max": round(max(one), 2), "samples": len(one), "period_s": 10.0}
