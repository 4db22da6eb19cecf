"""Process helpers for integration tests: real orchestrator / worker / learner processes on loopback, and the
``gplab`` CLI run as a child, all from the checkout (:data:`ROOT`)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from orchestrator.client.bus import call, open_client
from schemas import keys
from schemas.endpoints import STATUS
from schemas.errors import UnavailableError
from schemas.messages import StatusRequest

#: The checkout: the children run from here (``python -m ...``).
ROOT = Path(__file__).resolve().parents[2]


def gplab(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "orchestrator", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


class ProcGroup:
    """Children started by one test; :meth:`close` stops every one of them."""

    def __init__(self, log_dir: Path) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []
        self.log_dir = log_dir
        log_dir.mkdir(parents=True, exist_ok=True)

    def spawn(self, name: str, *argv: str, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        out = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - lives as long as the child
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        p = subprocess.Popen([sys.executable, "-m", *argv], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT,
                             env=full_env, start_new_session=True)
        self.procs.append(p)
        return p

    def orchestrator(self, endpoint: str, data_dir: Path, name: str = "orchestrator",
                     lease_ttl: float = 2.0, extra: Sequence[str] = ()) -> subprocess.Popen[bytes]:
        return self.spawn(name, "orchestrator", "orchestrator", "--listen", endpoint, "--data-dir", str(data_dir),
                          "--lease-ttl", str(lease_ttl), *extra)

    def worker(self, endpoint: str, name: str, robot: str = "cartpole", realtime: float = 0.0,
               extra: Sequence[str] = ()) -> subprocess.Popen[bytes]:
        return self.spawn(name, "workers.sim", "--robot", robot, "--connect", endpoint, "--id", name,
                          "--realtime", str(realtime), "--data-dir", str(self.data_dir), *extra)

    def learner(self, endpoint: str, name: str = "learner", extra: Sequence[str] = ()) -> subprocess.Popen[bytes]:
        return self.spawn(name, "workers.learner", "--connect", endpoint, "--id", name, "--data-dir",
                          str(self.data_dir), *extra)

    @property
    def data_dir(self) -> Path:
        """Where workers and learners save their Rerun recordings: ``data`` beside the log folder (the
        orchestrator's data dir in these tests), never the checkout's ``data/``."""
        return self.log_dir.parent / "data"

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-4000:]}" for p in self.log_dir.glob("*.log"))

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def wait_ready(endpoint: str, timeout: float = 30.0) -> None:
    """Until the orchestrator at ``endpoint`` answers a status query."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            s = open_client(endpoint)
        except UnavailableError:
            time.sleep(0.2)
            continue
        try:
            call(s, keys.DEFAULT_LAB, STATUS, StatusRequest(), timeout=2.0)
            return
        except UnavailableError:
            time.sleep(0.2)
        finally:
            s.close()
    raise TimeoutError(f"orchestrator at {endpoint} not ready after {timeout} s")
