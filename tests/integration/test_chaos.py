"""The chaos soak, short: 20 faults (kills, stops, full disks, oversize messages) while three experiments run,
then a strict experiment (one attempt per trial) under full disks and oversize messages; nothing lost."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers.procs import ROOT

pytestmark = pytest.mark.integration


def test_short_chaos_soak(tmp_path: Path) -> None:
    out = tmp_path / "chaos.json"
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "chaos.py"), "--faults", "20", "--trials", "45",
                          "--seed", "1", "--strict-trials", "12", "--strict-gap", "1.0", "--results", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=400)
    res = json.loads(out.read_text())
    checks = res["checks"]
    assert res["faults_injected"] >= 10, res["faults_by_kind"]
    assert checks["all_done"] and checks["trials_lost"] == 0 and checks["trials_counted_twice"] == 0, checks
    assert checks["files_check_exit_code"] == 0 and checks["trials_without_a_recorded_hash"] == 0, checks
    strict = res["strict_phase"]
    assert strict["checks"] == {"state": "done", "trials_done": 12, "budget": 12}, strict
    if res["settings"]["data_dir_on_tmpfs"]:  # as root: the disk filled during the strict phase
        assert strict["faults_by_kind"].get("disk_full", 0) >= 1, strict["faults_by_kind"]
    assert res["oversize"]["requests_while_up"] >= 3 and res["oversize"]["all_refused"], res["oversize"]
    assert res["passed"] and run.returncode == 0, run.stderr[-3000:]
