"""Child processes of the big-message tests: a lease holder that renews at a short TTL, and a flood of big requests.

``python -m tests.helpers.bigload hold ENDPOINT SECONDS OUT``: submit an experiment, lease its learn job as a
learner and renew it every third of its TTL for ``SECONDS`` or until the stop file (``OUT`` with the suffix
``.stop``) exists, then complete it; writes to ``OUT`` (JSON) every renewal's outcome and latency and the
completion's. ``python -m tests.helpers.bigload flood ENDPOINT KIND N MB OUT``: fire ``N`` requests of about
``MB`` megabytes at once (``KIND``: ``submit`` malformed submits of three shapes; ``complete`` completions of a
stale lease carrying ``MB`` of trial file) and write each answer's code. Each runs in its own process, so its
own bytes and parsing never share a GIL with the orchestrator or each other.
"""

from __future__ import annotations

import base64
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

from orchestrator.client.bus import Client, open_client, query
from schemas import keys
from schemas.endpoints import COMPLETE, LEASE, RENEW, SUBMIT
from schemas.errors import GplabError
from schemas.messages import Completion, LeaseRequest, RenewRequest, SubmitRequest, WorkerDescriptor
from tests.helpers.specs import make_spec

LEARNER = WorkerDescriptor(worker_id="holder-1", role="learner")


def hold(endpoint: str, seconds: float, out: Path) -> None:
    c = Client.connect(endpoint, timeout=10.0)
    try:
        c.call(SUBMIT, SubmitRequest(spec=make_spec(), request_id="holder-exp"))
        lease = c.call(LEASE, LeaseRequest(worker=LEARNER, wait_s=0)).lease
        assert lease is not None, "no learn job to hold"
        renewals: list[dict[str, Any]] = []
        out.write_text(json.dumps({"leased": True}))  # the flood starts once the lease is held
        end = time.monotonic() + seconds
        stop = out.with_suffix(".stop")
        while time.monotonic() < end and not stop.exists():
            t0 = time.monotonic()
            try:
                c.call(RENEW, RenewRequest(lease_id=lease.lease_id, worker_id=LEARNER.worker_id),
                       timeout=max(1.0, lease.ttl_s))
                code = "ok"
            except GplabError as e:
                code = e.code
            renewals.append({"code": code, "latency_s": time.monotonic() - t0})
            time.sleep(max(0.0, lease.ttl_s / 3 - (time.monotonic() - t0)))
        try:
            ack = c.call(COMPLETE, Completion(lease_id=lease.lease_id, worker_id=LEARNER.worker_id,
                                              outcome="failed", failure_reason="held for the test"))
            completion = "duplicate" if ack.duplicate else "accepted"
        except GplabError as e:
            completion = e.code
        out.write_text(json.dumps({"leased": True, "ttl_s": lease.ttl_s, "renewals": renewals,
                                   "completion": completion, "done": True}))
    finally:
        c.close()


def _submits(mb: float) -> list[bytes]:
    """Three malformed submits of about ``mb`` MB each: a huge list, a huge custom robot, a huge unknown field."""
    doc = json.loads(make_spec().model_dump_json())
    n = int(mb * 1e6)
    return [
        json.dumps({"spec": {**doc, "robot_variants": [{"pole_mass": 0.5}] * (n // 20)}}).encode(),
        json.dumps({"spec": {**doc, "robot": {"name": "big_bot", **{f"p{i}": [0.5] * 1000
                                                                    for i in range(n // 5000)}}}}).encode(),
        json.dumps({"spec": {**doc, "unexpected": [[1.5] * 100] * (n // 500)}}).encode(),
    ]


def flood(endpoint: str, kind: str, count: int, mb: float, out: Path) -> None:
    s = open_client(endpoint)
    if kind == "submit":
        shapes = _submits(mb)
        payloads = [(keys.orch_as(keys.DEFAULT_LAB, "submit", keys.ANONYMOUS), shapes[i % 3]) for i in range(count)]
    else:
        blob = base64.b64encode(b"\0" * int(mb * 1e6)).decode()
        payloads = [(keys.orch_as(keys.DEFAULT_LAB, "complete", keys.ANONYMOUS),
                     Completion(lease_id=f"stale-{i}", worker_id="flood", outcome="done",
                                mcap_b64=blob).model_dump_json().encode()) for i in range(count)]
    codes: list[str] = ["" for _ in payloads]

    def send(i: int, key: str, data: bytes) -> None:
        try:
            query(s, key, data, timeout=120.0)
            codes[i] = "reply"
        except GplabError as e:
            codes[i] = e.code

    threads = [threading.Thread(target=send, args=(i, k, d)) for i, (k, d) in enumerate(payloads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    s.close()
    out.write_text(json.dumps({"codes": codes}))


if __name__ == "__main__":
    if sys.argv[1] == "hold":
        hold(sys.argv[2], float(sys.argv[3]), Path(sys.argv[4]))
    else:
        flood(sys.argv[2], sys.argv[3], int(sys.argv[4]), float(sys.argv[5]), Path(sys.argv[6]))
