"""``gplab orchestrator --check``: committed files are verified against their size and sha256, orphans swept."""

from __future__ import annotations

import base64
import hashlib
from pathlib import Path

import pytest

from orchestrator.cli import main
from orchestrator.server.check import DataDirBusy, check, data_dir_lock
from orchestrator.server.daemon import Orchestrator
from schemas.messages import Completion, LeaseRequest
from tests.helpers.engine import SIM, Clock, open_engine, propose, result, tx
from tests.helpers.specs import make_spec
from tests.helpers.trial_files import file_for


def lab_with_two_trials(tmp: Path) -> tuple[str, list[Path]]:
    e = open_engine(tmp, Clock())
    exp = tx(e, e.submit, make_spec())
    propose(e, 2)
    for k in range(2):
        lease = tx(e, e.lease, LeaseRequest(worker=SIM))
        tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done",
                                     result=result(), mcap_b64=base64.b64encode(file_for(result(), seed=k)).decode()))
    e.store.close()
    return exp, sorted((tmp / "experiments" / exp / "trials").glob("*.mcap"))


def test_a_healthy_data_dir_checks_out_and_orphans_are_swept(tmp_path: Path, capsys) -> None:
    _, files = lab_with_two_trials(tmp_path)
    orphan = files[0].with_name("00009.mcap.tmp")
    orphan.write_bytes(b"half a file")
    rep = check(tmp_path)
    assert rep.ok and rep.trials_checked == 2 and rep.swept == [orphan] and not orphan.exists()
    assert main(["orchestrator", "--check", "--data-dir", str(tmp_path)]) == 0
    assert "no problems" in capsys.readouterr().out


def test_a_damaged_or_missing_file_is_a_problem(tmp_path: Path, capsys) -> None:
    _, files = lab_with_two_trials(tmp_path)
    files[0].write_bytes(files[0].read_bytes()[:-1] + b"X")  # same size, other bytes
    files[1].unlink()
    rep = check(tmp_path)
    assert not rep.ok and len(rep.problems) == 2
    assert any("sha256" in p and "trial 0" in p for p in rep.problems)
    assert any("missing" in p and "trial 1" in p for p in rep.problems)
    assert main(["orchestrator", "--check", "--data-dir", str(tmp_path)]) == 1
    assert "PROBLEM" in capsys.readouterr().out


def test_a_data_dir_in_use_is_not_checked(tmp_path: Path) -> None:
    lab_with_two_trials(tmp_path)
    with data_dir_lock(tmp_path):
        with pytest.raises(DataDirBusy), data_dir_lock(tmp_path):
            pass
        assert main(["orchestrator", "--check", "--data-dir", str(tmp_path)]) == 2


def lost_renames(tmp: Path) -> tuple[str, list[Path], list[bytes]]:
    """Two committed trials whose received files never made it out of incoming/ (a crash lost the renames)."""
    exp, files = lab_with_two_trials(tmp)
    contents = [f.read_bytes() for f in files]
    incoming = tmp / "incoming"
    for k, (f, data) in enumerate(zip(files, contents, strict=True)):
        f.rename(incoming / f"{hashlib.sha256(data).hexdigest()}-{k:08x}.mcap")
    return exp, files, contents


def test_a_lost_rename_is_redone_from_the_committed_digest(tmp_path: Path) -> None:
    _, files, contents = lost_renames(tmp_path)
    incoming = tmp_path / "incoming"
    (incoming / f"{'0' * 64}-deadbeef.mcap").write_bytes(b"a refused completion's file")
    # a file named with trial 1's digest whose bytes are not its: never moved into place
    forged = incoming / f"{hashlib.sha256(contents[1]).hexdigest()}-feedface.mcap"
    forged.write_bytes(b"X" * len(contents[1]))
    rep = check(tmp_path)
    assert rep.ok, rep.problems
    assert [f.read_bytes() for f in files] == contents
    assert len(rep.recovered) == 2 and all("into place" in line for line in rep.recovered)
    assert list(incoming.iterdir()) == [] and len(rep.swept) == 2


def test_the_orchestrator_redoes_lost_renames_when_it_starts(tmp_path: Path, endpoint: str) -> None:
    exp, files, contents = lost_renames(tmp_path)
    orch = Orchestrator(tmp_path, listen=[endpoint], monitor=False)
    try:
        assert [f.read_bytes() for f in files] == contents and list((tmp_path / "incoming").iterdir()) == []
        assert orch.engine.artifacts.read_trial(exp, 0) == contents[0]
    finally:
        orch.close()
