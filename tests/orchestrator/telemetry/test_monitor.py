"""The per-process Rerun sinks: files always written, a dead or slow viewer never stalls or crashes."""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import rerun as rr
from rerun.chunk import RrdReader

from orchestrator.telemetry.monitor import (
    APPLICATION_ID,
    Monitor,
    fresh_path,
    normalize_url,
    recording_files,
    rerun_dir,
)
from tests.helpers.ports import free_port
from tests.helpers.rrd import read_rows, recording_ids, scalars


def scalar_op(path: str, trial: int, value: float):  # type: ignore[no-untyped-def]
    def op(rec: rr.RecordingStream) -> None:
        rec.set_time("trial", sequence=trial)
        rec.log(path, rr.Scalars(value))

    return op


@pytest.fixture
def slow_url() -> Iterator[str]:
    """A port that accepts TCP connections (kernel backlog) and never answers: a hung viewer."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        yield f"rerun+http://127.0.0.1:{s.getsockname()[1]}/proxy"


def test_normalize_url() -> None:
    assert normalize_url(None) is None and normalize_url("  ") is None
    assert normalize_url("9876") == "rerun+http://127.0.0.1:9876/proxy"
    assert normalize_url("host:1234") == "rerun+http://host:1234/proxy"
    assert normalize_url("rerun+http://h:1/proxy") == "rerun+http://h:1/proxy"
    assert normalize_url("rerun+http://h:1") == "rerun+http://h:1/proxy"
    with pytest.raises(ValueError, match="rerun-url"):
        normalize_url("http://h:1/proxy")


def test_one_file_per_process_and_experiment(tmp_path: Path) -> None:
    m = Monitor("orchestrator", tmp_path)
    for i in range(3):
        m.log("exp-a", scalar_op("trials/cost", i, float(i) * 2))
    m.log("exp-b", scalar_op("trials/cost", 0, 7.0))
    m.close()
    a, b = recording_files(tmp_path, "exp-a"), recording_files(tmp_path, "exp-b")
    assert a == [rerun_dir(tmp_path, "exp-a") / "orchestrator.rrd"] and len(b) == 1
    assert recording_ids(a[0]) == [(APPLICATION_ID, "exp-a")]
    assert scalars(read_rows(a[0])["/trials/cost"], "trial") == [(0, 0.0), (1, 2.0), (2, 4.0)]


def test_a_restart_never_overwrites(tmp_path: Path) -> None:
    d = tmp_path / "rerun"
    first = fresh_path(d, "worker-w1")
    first.write_bytes(b"x")
    assert fresh_path(d, "worker-w1") == d / "worker-w1.1.rrd"
    assert fresh_path(d, "../evil").parent == d


def test_closed_experiment_reopens_as_a_new_part(tmp_path: Path) -> None:
    m = Monitor("worker", tmp_path)
    m.log_once("e", "geometry", scalar_op("static", 0, 1.0))
    m.log("e", scalar_op("x", 0, 1.0))
    m.close_experiment("e")
    m.log_once("e", "geometry", scalar_op("static", 0, 1.0))
    m.log_once("e", "geometry", scalar_op("static", 0, 2.0))  # same part: skipped
    m.log("e", scalar_op("x", 1, 2.0))
    m.close()
    files = recording_files(tmp_path, "e")
    assert [f.name for f in files] == ["worker.1.rrd", "worker.rrd"]
    second = read_rows(rerun_dir(tmp_path, "e") / "worker.1.rrd")
    assert scalars(second["/static"], "trial") == [(0, 1.0)] and scalars(second["/x"], "trial") == [(1, 2.0)]


def test_an_idle_recording_is_finalised(tmp_path: Path) -> None:
    m = Monitor("worker", tmp_path, idle_s=0.2)
    m.log("e", scalar_op("x", 0, 1.0))
    assert m.flush()
    first = rerun_dir(tmp_path, "e") / "worker.rrd"
    deadline = time.monotonic() + 5
    while "e" in m.files and time.monotonic() < deadline:
        time.sleep(0.05)
    RrdReader(first).store()  # only a finalised file (with its footer) has a store
    m.log("e", scalar_op("x", 1, 2.0))  # a later op opens a new part
    m.close()
    assert [f.name for f in recording_files(tmp_path, "e")] == ["worker.1.rrd", "worker.rrd"]


def test_a_failing_op_is_logged_once_and_the_rest_is_kept(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    def bad(rec: rr.RecordingStream) -> None:
        raise RuntimeError("boom")

    m = Monitor("p", tmp_path)
    with caplog.at_level(logging.WARNING, "gplab.monitor"):
        for i in range(5):
            m.log("e", bad)
            m.log("e", scalar_op("ok", i, float(i)))
        m.close()
    assert sum("boom" in r.getMessage() for r in caplog.records) == 1
    assert len(scalars(read_rows(*recording_files(tmp_path, "e"))["/ok"], "trial")) == 5


def test_a_full_queue_drops_instead_of_blocking(tmp_path: Path) -> None:
    m = Monitor("p", tmp_path, queue_size=2)

    def slow(rec: rr.RecordingStream) -> None:
        time.sleep(0.2)

    t0 = time.monotonic()
    for _ in range(50):
        m.log("e", slow)
    assert time.monotonic() - t0 < 0.1
    m.close()
    assert m.dropped > 0


@pytest.mark.parametrize("kind", ["dead", "slow"])
def test_unreachable_viewer_never_stalls_and_the_file_is_complete(tmp_path: Path, kind: str,
                                                                  request: pytest.FixtureRequest) -> None:
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy" if kind == "dead" else request.getfixturevalue("slow_url")
    m = Monitor("worker", tmp_path, url)
    t0 = time.monotonic()
    for i in range(500):
        m.log("e", scalar_op("trials/cost", i, float(i)))
    logged = time.monotonic() - t0
    assert m.flush(10.0)  # the file sink does not wait for the live one
    t1 = time.monotonic()
    m.close(timeout=10.0, live_timeout=1.0)
    closing = time.monotonic() - t1
    assert logged < 0.5 and closing < 4.0, (logged, closing)
    pts = scalars(read_rows(*recording_files(tmp_path, "e"))["/trials/cost"], "trial")
    assert pts == [(i, float(i)) for i in range(500)]


def _native_threads() -> int:
    return int(Path("/proc/self/status").read_text().split("Threads:")[1].split()[0])


def test_reopening_an_idle_recording_reuses_its_stream(tmp_path: Path) -> None:
    """An experiment's recording finalised while idle and logged to again gets a new file part, written by
    the same Rerun stream: Rerun never frees a stream's threads, so a new stream per part would leak two
    threads each time (a long-running learner had 700 of them)."""
    m = Monitor("learner", tmp_path, idle_s=0.3)
    counts = []
    for i in range(6):
        m.log("e", scalar_op("trials/cost", i, float(i)))
        assert m.flush(5.0)
        time.sleep(0.9)  # the sink thread finalises it after idle_s
        counts.append(_native_threads())
    m.close()
    files = recording_files(tmp_path, "e")
    assert len(files) == 6  # one part per reopening
    assert counts[-1] <= counts[1], counts  # no threads added after the first reopening
    pts = scalars(read_rows(*files)["/trials/cost"], "trial")
    assert pts == [(i, float(i)) for i in range(6)]
