"""Real processes on loopback: big messages neither stall the engine nor pile up bytes in the orchestrator.

An orchestrator process, a lease holder process renewing a learn job at a short TTL, and flood processes
firing big requests at once (each in its own process: their parsing shares no GIL with anyone). Issue 25,
item 4: three malformed submits of 18 MB held the engine thread about 8 s, and a healthy lease expired;
the receiver now decodes every request off the engine thread (large ones in a child process). Item 5:
twelve concurrent completions of 80 MiB raised the orchestrator's memory by 1.6 GiB; the bytes in
flight are now bounded (``--max-inflight-mib``) and a request beyond is refused ``busy``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.helpers.procs import ROOT, ProcGroup, wait_ready

pytestmark = pytest.mark.integration

#: The lease TTL: the default (3 s); on main the engine decoded the six 18 MB submits of one burst for
#: about 15 s (2.4 s each at load 1), and every renewal in between timed out.
TTL_S = 3.0


def _child(*argv: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "tests.helpers.bigload", *argv], cwd=ROOT,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_big_malformed_submits_leave_a_renewed_lease_alive(tmp_path: Path, endpoint: str) -> None:
    g = ProcGroup(tmp_path / "logs")
    g.orchestrator(endpoint, tmp_path / "data", lease_ttl=TTL_S, extra=["--no-rerun"])
    try:
        wait_ready(endpoint)
        held, flooded = tmp_path / "held.json", tmp_path / "flood.json"
        holder = _child("hold", endpoint, "120", str(held))  # renews until the flood is over
        deadline = time.monotonic() + 30
        while not held.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert held.exists(), g.logs()
        flood = _child("flood", endpoint, "submit", "6", "18", str(flooded))  # two of each shape, at once
        assert flood.wait(240) == 0, g.logs()
        time.sleep(2 * TTL_S)  # and a little longer: a lease the flood starved would expire now
        held.with_suffix(".stop").touch()
        assert holder.wait(60) == 0, g.logs()
        codes = json.loads(flooded.read_text())["codes"]
        assert codes == ["invalid"] * 6, codes  # refused with the reason, by the receiver
        got = json.loads(held.read_text())
        refused = [r for r in got["renewals"] if r["code"] != "ok"]
        worst = max(r["latency_s"] for r in got["renewals"])
        print(f"renewals {len(got['renewals'])}, worst latency {worst:.3f} s, load {os.getloadavg()}")
        assert not refused, (refused, g.logs())
        assert worst < TTL_S, got["renewals"]
        assert got["completion"] == "accepted", got  # the lease never expired: its completion stands
    finally:
        g.close()


def test_bytes_in_flight_are_bounded_and_refused_busy_beyond(tmp_path: Path, endpoint: str) -> None:
    g = ProcGroup(tmp_path / "logs")
    orch = g.orchestrator(endpoint, tmp_path / "data", lease_ttl=TTL_S,
                          extra=["--no-rerun", "--max-inflight-mib", "100"])
    try:
        wait_ready(endpoint)
        before = _rss_mib(orch.pid)
        flooded = tmp_path / "flood.json"
        flood = _child("flood", endpoint, "complete", "12", "60", str(flooded))  # 80 MB of base64 each
        peak = before
        while flood.poll() is None:
            peak = max(peak, _rss_mib(orch.pid))
            time.sleep(0.05)
        assert flood.returncode == 0, g.logs()
        codes = json.loads(flooded.read_text())["codes"]
        print(f"codes {codes}, rss {before:.0f} -> peak {peak:.0f} MiB, load {os.getloadavg()}")
        assert codes.count("busy") >= 8, codes  # at most one 80 MB message held at a time under a 100 MiB bound
        assert set(codes) <= {"busy", "stale_lease", "forbidden"}, codes  # the admitted ones reach the engine
        assert peak - before < 1024, (before, peak)
    finally:
        g.close()
