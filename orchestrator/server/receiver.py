"""The file receiver: trial files written and synced before the engine sees their completion.

Zenoh callbacks put every ``complete`` query on :attr:`FileReceiver.arriving`; this thread decodes a
batch, checks each trial MCAP's records (:mod:`orchestrator.server.trial_check`: a file that fails is
refused here with the record and field named, and nothing is written), writes each under ``incoming/``
and makes the batch durable with one sync (:meth:`ArtifactStore.receive`), then hands each completion to
the engine's inbox as a :class:`Prepared`. The engine only renames the file into place in the burst that
commits its trial.
Anything this stage cannot take (a request that does not decode, bad base64, a file over the bound, a
full disk) goes to the engine as it came, which refuses it or writes the file itself with the reasons
it always gives: this stage only moves work off the engine thread.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
from dataclasses import dataclass
from typing import Any

import zenoh
from pydantic import BaseModel

from orchestrator.server import codec
from orchestrator.server.artifacts import ArtifactStore, Incoming
from orchestrator.server.trial_check import check_trial_file, refusal
from schemas.endpoints import COMPLETE, encode
from schemas.errors import SpecError
from schemas.messages import Completion, ErrorReply

log = logging.getLogger("gplab.orchestrator")

#: Most requests taken in one go (by the engine's burst and by this receiver's batch).
BURST = 512


def send_reply(q: zenoh.Query, body: BaseModel | bytes) -> None:
    """Answer a query, once, and release it: an :class:`ErrorReply` as an error reply, bytes as they are."""
    try:
        payload = body if isinstance(body, bytes) else encode(body)
        if isinstance(body, ErrorReply):
            q.reply_err(payload)
        else:
            q.reply(q.key_expr, payload)  # zenoh ignores (and deprecates) a congestion_control argument here
    except Exception as e:
        log.debug("reply failed: %s", e)
    finally:
        q.drop()


def busy(max_inbox: int) -> ErrorReply:
    return ErrorReply(code="busy", message=f"{max_inbox} requests are waiting at the orchestrator; retry shortly")


@dataclass
class Prepared:
    """A completion the file receiver decoded, with its trial file already durable under ``incoming/``."""

    query: zenoh.Query
    request: Completion
    incoming: Incoming | None

    def drop_file(self) -> None:
        """Remove the received file unless the engine moved it to its trial."""
        if self.incoming is not None and not self.incoming.adopted:
            with contextlib.suppress(OSError):
                self.incoming.path.unlink()


class FileReceiver:
    """The receiver thread between the ``complete`` queryable and the engine's inbox."""

    def __init__(self, artifacts: ArtifactStore, inbox: queue.Queue[tuple[str, Any]], max_inbox: int,
                 stop: threading.Event) -> None:
        self.artifacts, self.inbox, self.max_inbox, self.stop = artifacts, inbox, max_inbox, stop
        self.arriving: queue.Queue[zenoh.Query] = queue.Queue(max_inbox)
        self.refused_busy = 0
        #: What killed the thread (as fatal as the engine's death: nothing would complete any more).
        self.crashed: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="gplab-files", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout)

    def _run(self) -> None:
        try:
            while not self.stop.is_set():
                try:
                    batch = [self.arriving.get(timeout=0.2)]
                except queue.Empty:
                    continue
                while len(batch) < BURST:
                    try:
                        batch.append(self.arriving.get_nowait())
                    except queue.Empty:
                        break
                self.receive(batch)
            while True:  # stopping: what is still arriving goes to the next orchestrator
                try:
                    send_reply(self.arriving.get_nowait(),
                               ErrorReply(code="unavailable", message="the orchestrator is stopping"))
                except queue.Empty:
                    break
        except BaseException as e:
            self.crashed = e
            log.critical("the file receiver died (%s: %s); the orchestrator exits", type(e).__name__, e,
                         exc_info=True)

    def receive(self, batch: list[zenoh.Query]) -> None:
        """Decode a batch of completions, write and sync their trial files in one go, pass them to the engine."""
        ready: list[tuple[zenoh.Query, Prepared | None]] = []
        blobs: list[bytes] = []
        owners: list[tuple[zenoh.Query, Completion]] = []
        for q in batch:
            try:
                req = COMPLETE.decode_request(q.payload.to_bytes() if q.payload is not None else b"")
                if req.mcap_b64 is None:
                    ready.append((q, Prepared(q, req, None)))
                    continue
                data = codec.decode_b64(req.mcap_b64, "mcap_b64")
                if len(data) > self.artifacts.max_bytes:
                    raise ValueError("too large")
            except Exception:
                ready.append((q, None))
                continue
            if reasons := check_trial_file(data, req):  # poison never reaches the store (nor the learner)
                send_reply(q, ErrorReply(code=SpecError.code, message=refusal(reasons)))
                continue
            blobs.append(data)
            owners.append((q, req))
        if blobs:
            try:
                received = self.artifacts.receive(blobs)
            except Exception as e:
                log.debug("receiving %d trial file(s) failed (%s); the engine writes them", len(blobs), e)
                ready += [(q, None) for q, _ in owners]
            else:
                ready += [(q, Prepared(q, req, inc)) for (q, req), inc in zip(owners, received, strict=True)]
        for q, prepared in ready:
            try:
                self.inbox.put_nowait((COMPLETE.name, q if prepared is None else prepared))
            except queue.Full:
                self.refused_busy += 1
                if prepared is not None:
                    prepared.drop_file()
                send_reply(q, busy(self.max_inbox))
