"""The fuzzing target: a running orchestrator seen through one session, its valid examples and the checks
(see :mod:`benchmarks.fuzzing`)."""

from __future__ import annotations

import base64
import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from hypothesis import strategies as st
from pydantic import BaseModel

from benchmarks.fuzzing.bounds import SLOW, bounded
from benchmarks.fuzzing.payloads import Payload, mutated, spec_docs
from orchestrator.client.bus import call, query
from robots.cards import spec_from_data
from schemas import keys
from schemas.endpoints import COMPLETE, ENDPOINTS, LEASE, STATUS, SUBMIT
from schemas.errors import GplabError, SpecError, UnavailableError
from schemas.messages import (
    Completion,
    Lease,
    LeaseRequest,
    Proposal,
    RenewReply,
    StatusRequest,
    SubmitRequest,
    TrialResult,
    WorkerDescriptor,
)
from schemas.specs import ExperimentSpec, RandomPolicySpec, TrialSpec

#: The refusal codes a bad request may get: anything else is a failure of the promise.
REFUSAL_CODES = frozenset({"invalid", "not_found", "stale_lease", "conflict", "too_large", "busy", "unreadable",
                           "storage_full"})
#: Seconds a query waits for its answer (a lease may park for its wait_s, at most 60 s).
TIMEOUT_S = 15.0
LEASE_TIMEOUT_S = 70.0

FUZZ_SIM = WorkerDescriptor(worker_id="fuzz-sim", role="sim", robot="cartpole", host="fuzz", pid=1)
FUZZ_LEARNER = WorkerDescriptor(worker_id="fuzz-learner", role="learner", host="fuzz", pid=2)


def _trial_file(total_cost: float, steps: int) -> bytes:
    """A real trial file whose records agree with a result of ``total_cost`` over ``steps`` (the orchestrator
    checks a completion's file against its result before it stores it)."""
    import numpy as np

    from schemas.messages import RolloutJob
    from schemas.robots import CartPoleConfig
    from schemas.specs import TaskConfig
    from workers.recording import Trajectory, write_trial_mcap

    rng = np.random.default_rng(0)
    result = TrialResult(total_cost=total_cost, success=False, steps=steps, interaction_s=0.1 * steps)
    traj = Trajectory(states=rng.standard_normal((steps + 1, 4)), actions=rng.standard_normal((steps, 1)),
                      costs=np.full(steps, total_cost / steps), times=np.arange(steps + 1) * 0.1, result=result,
                      dt=0.1)
    job = RolloutJob(experiment_id="fuzz", trial_index=0, robot=CartPoleConfig(), trial=TrialSpec(
        policy=RandomPolicySpec(), seed=0), task=TaskConfig(name="balance", duration_s=0.1 * steps))
    return write_trial_mcap(job, traj)


#: The home trial's file (a result of 1.0 over 5 steps) and the example completion's (12.5 over 10 steps).
HOME_MCAP, MCAP = _trial_file(1.0, 5), _trial_file(12.5, 10)
MODEL = b"fuzz: not a real safetensors file, the orchestrator keeps it as it is"


def _pool_spec() -> dict[str, Any]:
    """Experiments the fuzzer draws its leases from: a big budget, trivial trials."""
    return {"name": "fuzz-pool", "robot": {"name": "cartpole"}, "task": {"name": "balance", "duration_s": 0.5},
            "algorithm": {"kind": "random", "bounds": [[-1.0, 1.0]] * 4, "batch_size": 4},
            "budget": {"max_trials": 1000}}


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def _dump(m: Any) -> Any:
    return m.model_dump(mode="json")


@dataclass
class Answer:
    """How the orchestrator answered one payload.

    Attributes:
        endpoint: The endpoint's name.
        label: What was done to the example.
        kind: ``reply`` (decodes with the reply model), ``refusal`` (one of :data:`REFUSAL_CODES` with a
            message) or ``failure`` (anything else).
        code: ``ok`` for a reply, the refusal's code, or what failed (``error``, ``internal``,
            ``no_answer``, ``bad_reply``, ``empty_message``, an unknown code).
        message: The refusal's or failure's message.
        head: The payload's first bytes.
        size: The payload's length.
        seconds: The round trip.
        reply: The decoded reply (for a reply).
    """

    endpoint: str
    label: str
    kind: str
    code: str
    message: str
    head: bytes
    size: int
    seconds: float
    reply: Any = None

    @property
    def ok(self) -> bool:
        return self.kind != "failure"

    def describe(self) -> str:
        return (f"{self.endpoint}: {self.label}: {self.kind} {self.code}: {self.message[:300]!r} "
                f"(payload of {self.size} bytes, starting {self.head!r})")

    def record(self) -> dict[str, Any]:
        """A JSON-able summary (for the benchmark's report)."""
        return {"endpoint": self.endpoint, "label": self.label, "code": self.code, "message": self.message[:300],
                "size": self.size, "head": self.head.decode("utf-8", errors="backslashreplace")}


@dataclass
class _Held:
    lease: Lease
    since: float


@dataclass
class Target:
    """A running orchestrator seen through one session: valid examples with its real ids, and the checks.

    Args:
        session: A client session of the orchestrator's router.
        lab: The lab name.
        lease_ttl_s: The orchestrator's lease lifetime (a held lease is refreshed after half of it).
    """

    session: zenoh.Session
    lab: str = keys.DEFAULT_LAB
    lease_ttl_s: float = 30.0
    home: str = ""
    home_trial: int = 0
    victim: str | None = None
    held: dict[str, _Held] = field(default_factory=dict)
    #: Requests the target sent itself (setting up, refreshing leases): not fuzz messages.
    setup_calls: int = 0

    # ------------------------------------------------------------------ set-up
    def setup(self) -> Target:
        """Submit the home experiment and give it a recorded trial (index :attr:`home_trial`) and a model of
        iteration 0; on a fresh orchestrator (its learn job is the only one)."""
        self.home = self._submit(_pool_spec() | {"name": "fuzz-home"})
        learn = self._lease(FUZZ_LEARNER)
        if learn is None or learn.job.experiment_id != self.home:
            raise RuntimeError(f"the home experiment's learn job was not leased first (got {learn}); "
                               "is the orchestrator fresh?")
        self._propose(learn, 4, model=MODEL)
        rollout = self._lease(FUZZ_SIM)
        if rollout is None or rollout.job.kind != "rollout":
            raise RuntimeError(f"no rollout of the home experiment was queued (got {rollout})")
        self._call(COMPLETE, Completion(lease_id=rollout.lease_id, worker_id=FUZZ_SIM.worker_id, outcome="done",
                                        result=TrialResult(total_cost=1.0, success=False, steps=5, interaction_s=0.5),
                                        mcap_b64=_b64(HOME_MCAP)))
        self.home_trial = rollout.job.trial_index
        return self

    def _call(self, endpoint: Any, body: Any) -> Any:
        self.setup_calls += 1
        return call(self.session, self.lab, endpoint, body, timeout=TIMEOUT_S)

    def _submit(self, doc: dict[str, Any]) -> str:
        reply = self._call(SUBMIT, SubmitRequest(spec=spec_from_data(doc)))
        return str(reply.experiment_id)

    def _lease(self, worker: WorkerDescriptor) -> Lease | None:
        lease: Lease | None = self._call(LEASE, LeaseRequest(worker=worker, wait_s=0)).lease
        return lease

    def _propose(self, learn: Lease, n: int, model: bytes | None = None) -> None:
        job = learn.job
        assert job.kind == "learn"
        trials = [TrialSpec(policy=RandomPolicySpec(), seed=k) for k in range(min(n, job.remaining_trials))]
        proposal = Proposal(iteration=job.iteration, trials=trials, model_b64=_b64(model) if model else None)
        self._call(COMPLETE, Completion(lease_id=learn.lease_id, worker_id=FUZZ_LEARNER.worker_id, outcome="done",
                                        proposal=proposal))

    # ------------------------------------------------------------------ leases and the experiment to cancel
    def lease(self, kind: str) -> Lease | None:
        """A live lease of a ``learn`` or ``rollout`` job held by the fuzzer's learner or sim worker, or
        ``None`` if none can be had (the orchestrator refuses more experiments)."""
        held = self.held.get(kind)
        if held is not None and time.monotonic() - held.since < self.lease_ttl_s / 2:
            return held.lease
        self.held.pop(kind, None)
        try:
            lease = self._fresh_learn() if kind == "learn" else self._fresh_rollout()
        except GplabError:
            return None
        if lease is not None:
            self.held[kind] = _Held(lease, time.monotonic())
        return lease

    def _fresh_learn(self) -> Lease | None:
        lease = self._lease(FUZZ_LEARNER)
        if lease is None:
            self._submit(_pool_spec())
            lease = self._lease(FUZZ_LEARNER)
        return lease

    def _fresh_rollout(self) -> Lease | None:
        lease = self._lease(FUZZ_SIM)
        for _ in range(3):
            if lease is not None:
                break
            learn = self._fresh_learn()
            if learn is None:
                return None
            self._propose(learn, 16)
            lease = self._lease(FUZZ_SIM)
        return lease

    def victim_id(self) -> str:
        """A running experiment that a cancel may end (a new one once it was cancelled)."""
        if self.victim is None:
            try:
                self.victim = self._submit(_pool_spec() | {"name": "fuzz-victim"})
            except GplabError:
                return self.home
        return self.victim

    def observe(self, name: str, variant: str, answer: Answer) -> None:
        """Forget what the answered message used up: a completed lease, a cancelled experiment."""
        kind = "learn" if variant.startswith("learn") else "rollout"
        gone = answer.code in ("stale_lease", "conflict")
        if name == "complete":
            gone = gone or answer.kind == "reply"
        elif name == "renew":
            gone = gone or (isinstance(answer.reply, RenewReply) and answer.reply.cancelled)
        if gone and name in ("complete", "renew"):
            self.held.pop(kind, None)
        elif name == "cancel" and (answer.kind == "reply" or answer.code in ("conflict", "not_found")):
            self.victim = None

    # ------------------------------------------------------------------ examples
    def variants(self, name: str) -> list[str]:
        """The example requests of an endpoint, by name."""
        return {
            "submit": [f"{form}-{alg}" for alg in spec_docs() for form in ("bare", "request")],
            "status": ["all", "one"],
            "trials": ["home"],
            "cancel": ["victim"],
            "workers": ["all"],
            "lease": ["sim", "learner"],
            "renew": ["rollout", "learn"],
            "complete": ["rollout-done", "rollout-failed", "learn-done", "learn-failed"],
            "trial-data": ["home"],
            "model-data": ["home"],
            "models": ["all"],
        }[name]

    def example(self, name: str, variant: str) -> Any:
        """A valid request of endpoint ``name`` as a JSON tree, with the orchestrator's real ids."""
        if name == "models":
            return {}
        if name == "submit":
            form, alg = variant.split("-", 1)
            spec = spec_docs()[alg]
            return spec if form == "bare" else {"spec": spec, "request_id": f"fuzz-request-{alg}"}
        if name == "status":
            return {} if variant == "all" else {"experiment_id": self.home}
        if name == "trials":
            return {"experiment_id": self.home}
        if name == "cancel":
            return {"experiment_id": self.victim_id()}
        if name == "workers":
            return {}
        if name == "lease":
            worker = FUZZ_SIM if variant == "sim" else FUZZ_LEARNER
            return {"worker": _dump(worker) | {"worker_id": f"fuzz-poll-{variant}"}, "wait_s": 0}
        if name == "renew":
            lease = self.lease(variant)
            return {"lease_id": lease.lease_id if lease else "fuzz-no-lease", "worker_id": _worker(variant)}
        if name == "complete":
            return self._completion(variant)
        if name == "trial-data":
            return {"experiment_id": self.home, "index": self.home_trial}
        if name == "model-data":
            return {"experiment_id": self.home, "iteration": 0}
        raise KeyError(name)

    def _completion(self, variant: str) -> dict[str, Any]:
        kind, outcome = variant.split("-")
        lease = self.lease(kind)
        doc: dict[str, Any] = {"lease_id": lease.lease_id if lease else "fuzz-no-lease", "worker_id": _worker(kind),
                               "outcome": outcome}
        if outcome == "failed":
            return doc | {"failure_reason": "fuzz: the worker gave up", "retryable": True}
        if kind == "rollout":
            return doc | {"result": {"total_cost": 12.5, "success": False, "steps": 10, "interaction_s": 1.0,
                                     "failure_reason": None, "violated": False, "violation_step": None},
                          "mcap_b64": _b64(MCAP),
                          "next_lease": {"worker": _dump(FUZZ_SIM), "wait_s": 0}}
        job = lease.job if lease else None
        iteration = job.iteration if job is not None and job.kind == "learn" else 0
        room = job.remaining_trials if job is not None and job.kind == "learn" else 4
        ref = {"iteration": iteration, "sha256": hashlib.sha256(MODEL).hexdigest(), "size": len(MODEL)}
        trials = [
            {"policy": {"kind": "random"}, "seed": 1, "iteration": iteration},
            {"policy": {"kind": "linear", "weights": [[0.1, -0.2, 3.0, 0.4]], "bias": [0.0],
                        "reference": "target", "saturation": "sin"}, "seed": 2},
            {"policy": {"kind": "pilco", "params": {"type": "rbf", "version": 1, "state_dim": 4, "angle_idx": [2],
                                                    "u_max": [10.0], "centres": [[0.0, 0.0, 0.0, 0.0, 0.0]],
                                                    "targets": [[0.5]], "log_lengthscales": [[0.0]] * 5,
                                                    "log_signal_std": [0.0], "log_noise_std": [-4.6]}},
             "seed": 3},
            {"policy": {"kind": "gpmpc", "model": ref, "horizon": 5, "mode": "chance", "delta": 0.05,
                        "constraints": [{"coeffs": [1.0, 0.0, 0.0, 0.0], "upper": 0.4}], "cost_width": 0.25},
             "seed": 4},
        ][:room]
        return doc | {"proposal": {"iteration": iteration, "trials": trials, "stop": False, "message": "fuzz",
                                   "expected_cost_before": 10.0, "expected_cost_after": 8.0,
                                   "diagnostics": {"nll": 1.5, "fit_s": 0.2},
                                   "predictions": {"kind": "trajectory", "means": [[1.0, 2.0], [3.0, 4.0]],
                                                   "stds": [[0.1, 0.1], [0.2, 0.2]], "expected_costs": [0.5],
                                                   "dt": 0.1, "state_names": ["a", "b"]},
                                   "model_b64": _b64(MODEL)},
                      "next_lease": {"worker": _dump(FUZZ_LEARNER), "wait_s": 0}}

    # ------------------------------------------------------------------ sending and classifying
    def send(self, name: str, payload: Payload) -> Answer:
        """Send one payload to endpoint ``name`` with :func:`orchestrator.client.bus.query`, classify the answer."""
        endpoint = ENDPOINTS[name]
        head, size = payload.data[:64], len(payload.data)
        timeout = LEASE_TIMEOUT_S if name == "lease" else TIMEOUT_S
        t0 = time.perf_counter()

        def answer(kind: str, code: str, message: str = "", reply: Any = None) -> Answer:
            return Answer(name, payload.label, kind, code, message, head, size, time.perf_counter() - t0, reply)

        try:
            raw = query(self.session, keys.orch(self.lab, name), payload.data, timeout=timeout)
        except UnavailableError as e:
            return answer("failure", "no_answer", str(e))
        except GplabError as e:  # query maps the code back to its class; an unknown code is GplabError ("error")
            if e.code not in REFUSAL_CODES:
                return answer("failure", e.code, str(e))
            if not str(e).strip():
                return answer("failure", "empty_message", f"a {e.code} refusal without a message")
            return answer("refusal", e.code, str(e))
        try:
            reply = endpoint.decode_reply(raw)
        except SpecError as e:
            return answer("failure", "bad_reply", f"{e}; reply starts {raw[:64]!r}")
        return answer("reply", "ok", reply=reply)


def _worker(kind: str) -> str:
    return FUZZ_LEARNER.worker_id if kind == "learn" else FUZZ_SIM.worker_id


# ----------------------------------------------------------------------------------------- after a batch


def status_answers(session: zenoh.Session, lab: str = keys.DEFAULT_LAB) -> str | None:
    """``None`` when a status request of every experiment still answers, else what went wrong."""
    try:
        call(session, lab, STATUS, StatusRequest(), timeout=TIMEOUT_S)
    except Exception as e:
        return f"status did not answer: {type(e).__name__}: {e}"
    return None


def reopen_problems(data_dir: Path) -> list[str]:
    """Reopen a closed orchestrator's database (``Store`` + ``Engine`` on ``data_dir``) and read every
    experiment back; returns the problems (empty: it restarted cleanly, nothing quarantined)."""
    from orchestrator.server.artifacts import ArtifactStore
    from orchestrator.server.engine import Engine
    from orchestrator.server.store import Store

    problems: list[str] = []
    try:
        store = Store(data_dir / "gplab.db")
    except Exception as e:
        return [f"the database does not open: {type(e).__name__}: {e}"]
    try:
        engine = Engine(store, ArtifactStore(data_dir))
        problems += [f"experiment {exp} quarantined: {why}" for exp, why in engine.quarantined]
        engine.queries.status()
        for row in store.experiments():
            why = engine.queries.unreadable(row.id)
            if why is not None:
                problems.append(f"experiment {row.id} cannot be read back: {why}")
            engine.queries.trial_records(row.id)
            engine.queries.proposals(row.id)
    except Exception as e:
        problems.append(f"reading the database back raised {type(e).__name__}: {e}")
    finally:
        store.close()
    return problems


def request_model(name: str, variant: str) -> type[BaseModel]:
    """The model an example request of endpoint ``name`` validates as (a bare submit is a spec)."""
    return ExperimentSpec if name == "submit" and variant.startswith("bare") else ENDPOINTS[name].request


def fuzz_one(target: Target, draw: Callable[[st.SearchStrategy[Any]], Any], name: str | None = None) -> Answer:
    """Draw one fuzz message (an endpoint unless ``name`` is given, one of its examples, a mutation of it),
    send it and return the answer; ``draw`` is Hypothesis's ``data.draw``."""
    if name is None:
        name = draw(st.sampled_from(list(ENDPOINTS)))
    variant = draw(st.sampled_from(target.variants(name)))
    doc = target.example(name, variant)
    at_a_bound = draw(st.integers(0, 4)) == 0  # a fifth of the messages: one field at its bound or just beyond
    payload = draw(bounded(request_model(name, variant), doc, SLOW) if at_a_bound else mutated(doc))
    answer = target.send(name, payload)
    target.observe(name, variant, answer)
    return answer
