"""Trial and model files: durable writes, staged writes published once per burst, discarded on rollback."""

from __future__ import annotations

import errno
from pathlib import Path

import pytest

from orchestrator.server import artifacts
from orchestrator.server.artifacts import ArtifactStore
from schemas.errors import NotFoundError, TooLargeError


def test_an_ungrouped_write_is_in_place_at_once(tmp_path: Path) -> None:
    a = ArtifactStore(tmp_path)
    path = a.write_trial("e-1", 3, b"mcap")
    assert path == tmp_path / "experiments" / "e-1" / "trials" / "00003.mcap" and a.read_trial("e-1", 3) == b"mcap"
    with pytest.raises(NotFoundError):
        a.read_trial("e-1", 4)
    with pytest.raises(TooLargeError):
        ArtifactStore(tmp_path, max_bytes=3).write_trial("e-1", 5, b"mcap")
    with pytest.raises(ValueError, match="not allowed"):
        a.write_trial("../escape", 0, b"x")  # names come only from validated ids


@pytest.mark.parametrize("use_syncfs", [True, False], ids=["syncfs", "fsync-per-file"])
def test_grouped_writes_appear_at_publish_and_a_rollback_discards_its_own(tmp_path: Path, use_syncfs: bool) -> None:
    a = ArtifactStore(tmp_path)
    a.grouped, a.use_syncfs = True, use_syncfs
    a.write_trial("e-1", 0, b"first")
    mark = a.mark()
    a.write_trial("e-1", 1, b"rolled back")
    a.write_model("e-1", 2, b"model")
    folder = tmp_path / "experiments" / "e-1"
    assert not (folder / "trials" / "00000.mcap").exists()  # staged, not yet in place
    staged = sorted(p.name for p in folder.rglob("*.tmp"))
    assert staged == ["00000.mcap.tmp", "00001.mcap.tmp", "00002.safetensors.tmp"]
    a.discard(mark)  # the second request failed after staging: its files go, the first's stay staged
    assert a.publish() == 1
    assert a.read_trial("e-1", 0) == b"first" and not (folder / "trials" / "00001.mcap").exists()
    assert not list(folder.rglob("*.tmp")) and a.publish() == 0
    with pytest.raises(NotFoundError):
        a.read_model("e-1", 2)


def test_the_c_library_has_syncfs_here() -> None:
    assert artifacts._SYNCFS is not None  # Linux with glibc: the fast path is the one measured


def test_a_failed_sync_removes_every_file_of_the_burst(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    a = ArtifactStore(tmp_path)
    a.grouped = True
    a.write_trial("e-1", 0, b"a")
    a.write_model("e-1", 1, b"m")

    def full(folder: Path) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(artifacts, "_syncfs", full)
    with pytest.raises(OSError) as err:
        a.publish()
    assert artifacts.disk_full(err.value)
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []  # neither the temporary nor the placed names
    monkeypatch.undo()
    a.write_trial("e-1", 0, b"again")  # the retry of the burst
    assert a.publish() == 1 and a.read_trial("e-1", 0) == b"again"


def test_orphans_of_a_cut_off_write_are_swept(tmp_path: Path) -> None:
    a = ArtifactStore(tmp_path)
    a.grouped = True
    a.write_trial("e-1", 0, b"never published")  # the process dies before publish
    b = ArtifactStore(tmp_path)  # the next start
    assert [p.name for p in b.sweep_temporary()] == ["00000.mcap.tmp"] and not list(tmp_path.rglob("*.tmp"))


def test_received_files_are_synced_once_adopted_by_a_rename_and_rolled_back(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    a = ArtifactStore(tmp_path)
    a.grouped = True
    syncs: list[Path] = []
    real = artifacts._syncfs
    monkeypatch.setattr(artifacts, "_syncfs", lambda folder: (syncs.append(folder), real(folder))[1])
    one, two = a.receive([b"first", b"second"])
    assert syncs == [a.incoming]  # one sync for the batch
    assert one.path.read_bytes() == b"first" and one.path.name.startswith(one.sha256 + "-") and one.size == 5
    mark = a.mark()
    a.adopt_trial("e-1", 0, one)
    assert one.adopted and a.read_trial("e-1", 0) == b"first" and not one.path.exists()
    a.adopt_trial("e-1", 1, two)
    a.discard(a.mark() - 1)  # the second request rolled back: its file goes from its place
    assert not a.trial_path("e-1", 1).exists()
    assert a.publish() == 1 and syncs == [a.incoming]  # adopted files need no second sync
    assert a.read_trial("e-1", 0) == b"first" and mark == 0
    with pytest.raises(TooLargeError):
        ArtifactStore(tmp_path, max_bytes=3).receive([b"four"])


def test_a_failed_receive_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    a = ArtifactStore(tmp_path)

    def full(folder: Path) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(artifacts, "_syncfs", full)
    with pytest.raises(OSError):
        a.receive([b"x", b"y"])
    assert list(a.incoming.iterdir()) == []


def test_a_failed_publish_removes_the_adopted_files_of_the_burst_too(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    a = ArtifactStore(tmp_path)
    a.grouped = True
    (inc,) = a.receive([b"adopted"])
    a.adopt_trial("e-1", 0, inc)
    a.write_model("e-1", 1, b"model")

    def full(folder: Path) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(artifacts, "_syncfs", full)
    with pytest.raises(OSError):
        a.publish()
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []
