"""The Python SDK: submit experiments and follow them (a Zenoh client; never touches the database).

Example::

    from orchestrator.client.sdk import Lab
    from robots.cards import load_spec  # the spec loader with the robot-card checks

    with Lab.connect("tcp/127.0.0.1:7447") as lab:
        exp = lab.submit(load_spec("examples/cartpole-bo-balance.yaml"))
        exp.wait(on_event=print)
        print(exp.best())
"""

from __future__ import annotations

import contextlib
import queue
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from types import TracebackType

import zenoh

from orchestrator.client.bus import Client
from orchestrator.client.pages import all_proposals, all_trials, pages
from robots.cards import check_spec, load_spec
from robots.user.loading import preflight
from schemas import keys
from schemas.endpoints import CANCEL, MODEL_DATA, MODELS, STATUS, SUBMIT, TRIAL_DATA, TRIALS, WORKERS, parse
from schemas.errors import GplabError
from schemas.messages import (
    TRIALS_PAGE,
    CancelRequest,
    ExperimentStatus,
    ModelDataRequest,
    ModelsRequest,
    NamedModel,
    ProgressEvent,
    Proposal,
    StatusReply,
    StatusRequest,
    SubmitRequest,
    TrialDataRequest,
    TrialRecord,
    TrialsReply,
    TrialsRequest,
    WorkersRequest,
    WorkerStatus,
)
from schemas.specs import ExperimentSpec


class Lab:
    """A connection to one lab's orchestrator.

    Args:
        client: The session bound to the lab (:meth:`connect` opens one).
    """

    def __init__(self, client: Client) -> None:
        self.client = client

    @classmethod
    def connect(cls, endpoint: str | None = None, lab: str = keys.DEFAULT_LAB, timeout: float = 10.0) -> Lab:
        """Connect to the orchestrator at ``endpoint`` (default: ``GPLAB_CONNECT`` or the local one).

        Raises:
            UnavailableError: no orchestrator answers there.
        """
        return cls(Client.connect(endpoint, lab, timeout))

    @property
    def session(self) -> zenoh.Session:
        """The Zenoh session (for subscribers of one's own)."""
        return self.client.session

    @property
    def lab(self) -> str:
        """The lab name."""
        return self.client.lab

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> Lab:
        return self

    def __exit__(self, t: type[BaseException] | None, v: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def submit(self, spec: ExperimentSpec | str | Path, retries: int = 3) -> Experiment:
        """Submit a spec (a model or a YAML/JSON file path).

        The submit carries a fresh request id; a transient failure (no answer, busy, could not commit)
        is retried with the same id, so a submit whose reply was lost never creates a second experiment.

        Raises:
            SpecError: the spec was refused (the message names each offending field; for a robot whose simulator
                alone can judge its card, an MJCF model, built first: :func:`robots.user.loading.preflight`).
            UnavailableError: still no answer after ``retries`` more tries.
        """
        spec = load_spec(spec) if not isinstance(spec, ExperimentSpec) else check_spec(spec)  # refused before sending
        spec = preflight(spec)  # an MJCF model MuJoCo cannot compile, too (in a child process: no MuJoCo here)
        req = SubmitRequest(spec=spec, request_id=f"submit-{uuid.uuid4().hex}")
        for attempt in range(retries + 1):
            try:
                return Experiment(self, self.client.call(SUBMIT, req).experiment_id)
            except GplabError as e:
                if not e.retryable or attempt == retries:
                    raise
                time.sleep(min(2.0, 0.2 * 2**attempt))
        raise AssertionError("not reached")

    def experiment(self, experiment_id: str) -> Experiment:
        return Experiment(self, experiment_id)

    def experiments(self) -> list[ExperimentStatus]:
        return self.status().experiments

    def status(self) -> StatusReply:
        """Every experiment's status and the lab's own state (``storage_full``: leasing is paused)."""
        return self.client.call(STATUS, StatusRequest())

    def workers(self) -> list[WorkerStatus]:
        return self.client.call(WORKERS, WorkersRequest()).workers

    def models(self, name: str | None = None) -> list[NamedModel]:
        """The named models (meta-RL), by name: who holds each and the artifact it points to now
        (``NamedModel.ref()``; ``None`` until the holder's learner ships one).

        Raises:
            NotFoundError: ``name`` names no model.
        """
        return self.client.call(MODELS, ModelsRequest(name=name)).models

    def model_data(self, experiment_id: str, iteration: int) -> bytes:
        """The bytes of the model artifact learn iteration ``iteration`` of ``experiment_id`` stored (a GP model,
        a behaviour map: ``orch/model-data``).

        Raises:
            NotFoundError: that iteration stored none.
        """
        data: bytes = self.client.call(MODEL_DATA, ModelDataRequest(experiment_id=experiment_id, iteration=iteration))
        return data


class Experiment:
    """A handle on one submitted experiment."""

    def __init__(self, lab: Lab, experiment_id: str) -> None:
        self.lab = lab
        self.id = experiment_id

    def __repr__(self) -> str:
        return f"Experiment({self.id!r})"

    def status(self) -> ExperimentStatus:
        return self.lab.client.call(STATUS, StatusRequest(experiment_id=self.id)).experiments[0]

    def trials(self, since: int = 0) -> list[TrialRecord]:
        """Every trial (index ``>= since``), in index order, paged through ``orch/trials``; a trial of a robot
        variant names it (``spec.variant``) and what it overrides of the robot (``variant_overrides``;
        :func:`schemas.specs.format_overrides` writes it short)."""
        return all_trials(self._call, self.id, since)

    def trial_pages(self, since: int = 0, limit: int = TRIALS_PAGE) -> Iterator[list[TrialRecord]]:
        """The trials one page (at most ``limit``) at a time, for an experiment too large to hold at once."""
        for reply in pages(self._call, self.id, since=since, limit=limit, proposals=False):
            yield reply.trials

    def proposals(self) -> list[Proposal]:
        """Every proposal of the learner, in iteration order (paged)."""
        return all_proposals(self._call, self.id)

    def _call(self, req: TrialsRequest) -> TrialsReply:
        return self.lab.client.call(TRIALS, req)

    def best(self) -> TrialRecord | None:
        """The done trial with the lowest total cost, or ``None`` before any trial finished."""
        done = [t for t in self.trials() if t.state == "done" and t.result and not t.result.failure_reason]
        return min(done, key=lambda t: (t.result.total_cost, t.index)) if done else None  # type: ignore[union-attr]

    def trial_data(self, index: int) -> bytes:
        """The recorded MCAP bytes of one trial."""
        return self.lab.client.call(TRIAL_DATA, TrialDataRequest(experiment_id=self.id, index=index))

    def cancel(self) -> ExperimentStatus:
        return self.lab.client.call(CANCEL, CancelRequest(experiment_id=self.id)).experiments[0]

    def events(self) -> EventStream:
        return EventStream(self.lab, self.id)

    def wait(self, timeout: float | None = None, on_event: Callable[[ProgressEvent], None] | None = None,
             poll_s: float = 2.0) -> ExperimentStatus:
        """Block until the experiment is no longer running; calls ``on_event`` for each progress event.

        Raises:
            TimeoutError: still running after ``timeout`` seconds.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        with self.events() as stream:
            st = self.status()
            while st.state == "running":
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise TimeoutError(f"experiment {self.id} still running after {timeout} s")
                ev = stream.next(min(poll_s, left) if left is not None else poll_s)
                if ev is not None and on_event is not None:
                    on_event(ev)
                if ev is None or ev.kind == "finished":
                    st = self.status()
            return st


class EventStream:
    """Progress events of one experiment, from a Zenoh subscriber (handed off from its thread)."""

    def __init__(self, lab: Lab, experiment_id: str) -> None:
        self._q: queue.Queue[ProgressEvent] = queue.Queue()
        self._sub = lab.session.declare_subscriber(keys.events(lab.lab, experiment_id), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(GplabError):
            self._q.put(parse(ProgressEvent, sample.payload.to_bytes()))

    def next(self, timeout: float | None = None) -> ProgressEvent | None:
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> EventStream:
        return self

    def __exit__(self, t: type[BaseException] | None, v: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
