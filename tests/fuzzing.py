"""Fuzzing the orchestrator's endpoints: valid example requests, Hypothesis strategies that break them, and
the checks that every answer is a valid reply or a clear refusal (ARCHITECTURE.md section 4: "no message
can take the lab down").

Shared by ``tests/orchestrator/server/test_fuzz.py`` (an in-process daemon, a few hundred messages) and
``benchmarks/fuzz.py`` (a real orchestrator process, 10,000 messages by default).

* :class:`Target` holds a session to a running orchestrator and builds, for every endpoint of
  :data:`schemas.endpoints.ENDPOINTS`, valid example requests as JSON trees (:meth:`Target.example`) with
  the daemon's real ids where they matter: an experiment it has (with a recorded trial and a model
  artifact), an experiment to cancel, leases it handed out (refreshed when a message used them up).
* :func:`mutated` is the Hypothesis strategy of one broken payload built from an example: a node of
  the tree replaced by ``NaN``/``Infinity`` tokens, huge or negative numbers, a wrong type, a 100k
  character string, nesting 1000 deep; an unknown key added, a required key dropped, a list repeated
  past its bounds; or the whole payload truncated, random bytes, empty, or a JSON value of the wrong
  kind. :func:`oversize` is a payload just over :data:`~schemas.messages.MAX_MESSAGE_BYTES` (large:
  send it only a couple of times).
* :meth:`Target.send` sends one payload with :func:`orchestrator.client.bus.query` and classifies the
  answer (:class:`Answer`): a reply that decodes with the endpoint's reply model, a refusal with one of
  :data:`REFUSAL_CODES` and a message, or a failure (code ``error``/``internal``, no answer, a reply
  that does not decode).
* :func:`status_answers` and :func:`reopen_problems` are the checks after a batch: the orchestrator still
  answers, and its database reopens (:class:`~orchestrator.server.store.Store` + ``Engine``) with no
  exception, no experiment quarantined and every experiment readable.
"""

from __future__ import annotations

import base64
import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from hypothesis import strategies as st

from orchestrator.client.bus import call, query
from schemas import keys
from schemas.endpoints import COMPLETE, ENDPOINTS, LEASE, STATUS, SUBMIT
from schemas.errors import GplabError, SpecError, UnavailableError
from schemas.messages import (
    MAX_MESSAGE_BYTES,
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
from schemas.specs import RandomPolicySpec, TrialSpec, spec_from_data

#: The refusal codes a bad request may get: anything else is a failure of the promise.
REFUSAL_CODES = frozenset({"invalid", "not_found", "stale_lease", "conflict", "too_large", "busy", "unreadable",
                           "storage_full"})
#: Seconds a query waits for its answer (a lease may park for its wait_s, at most 60 s).
TIMEOUT_S = 15.0
LEASE_TIMEOUT_S = 70.0

FUZZ_SIM = WorkerDescriptor(worker_id="fuzz-sim", role="sim", robot="cartpole", host="fuzz", pid=1)
FUZZ_LEARNER = WorkerDescriptor(worker_id="fuzz-learner", role="learner", host="fuzz", pid=2)
MCAP = b"fuzz: not a real MCAP file, the orchestrator keeps it as it is"
MODEL = b"fuzz: not a real safetensors file, the orchestrator keeps it as it is"


# ----------------------------------------------------------------------------------------- JSON trees


@dataclass(frozen=True)
class Raw:
    """A JSON token written as it is (``NaN``, ``Infinity``, a 5000-digit number, nesting 1000 deep)."""

    token: str


def dumps(doc: Any) -> bytes:
    """The JSON text of a tree whose leaves may be :class:`Raw` tokens (strings ASCII-escaped)."""
    return _dumps(doc).encode()


def _dumps(doc: Any) -> str:
    if isinstance(doc, Raw):
        return doc.token
    if isinstance(doc, dict):
        return "{" + ", ".join(json.dumps(str(k)) + ": " + _dumps(v) for k, v in doc.items()) + "}"
    if isinstance(doc, list):
        return "[" + ", ".join(_dumps(v) for v in doc) + "]"
    return json.dumps(doc)


JsonPath = tuple[str | int, ...]


def nodes(doc: Any, path: JsonPath = ()) -> list[JsonPath]:
    """Every node of the tree (the root first), as paths of keys and list indices."""
    out = [path]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += nodes(v, (*path, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += nodes(v, (*path, i))
    return out


def get(doc: Any, path: JsonPath) -> Any:
    for p in path:
        doc = doc[p]
    return doc


def replace(doc: Any, path: JsonPath, fn: Callable[[Any], Any]) -> Any:
    """A copy of the tree with the node at ``path`` replaced by ``fn(node)`` (the rest shared)."""
    if not path:
        return fn(doc)
    head, rest = path[0], path[1:]
    if isinstance(doc, dict):
        return {k: (replace(v, rest, fn) if k == head else v) for k, v in doc.items()}
    out = list(doc)
    out[head] = replace(out[head], rest, fn)  # type: ignore[index]
    return out


def where(path: JsonPath) -> str:
    return ".".join(str(p) for p in path) or "(root)"


def _deep_list(depth: int) -> Raw:
    return Raw("[" * depth + "]" * depth)


def _deep_dict(depth: int) -> Raw:
    return Raw('{"a": ' * depth + "0" + "}" * depth)


#: What a node may be replaced with: (label, value).
VALUES: list[tuple[str, Any]] = [
    ("NaN", Raw("NaN")), ("Infinity", Raw("Infinity")), ("-Infinity", Raw("-Infinity")),
    ("1e308", 1e308), ("-1e308", -1e308), ("1e309", Raw("1e309")), ("10**30", 10**30), ("-10**30", -(10**30)),
    ("10**300", 10**300), ("5000 digits", Raw("1" + "0" * 5000)), ("-1", -1), ("0", 0), ("-0.0", -0.0),
    ("2**63", 2**63), ("2**64", 2**64), ("5e-324", 5e-324), ("0.5", 0.5),
    ("string", "fuzz"), ("numeric string", "1.5"), ("empty string", ""), ("list", []), ("object", {}),
    ("null", None), ("true", True), ("false", False), ("list of null", [None]),
    ("100k string", "x" * 100_000), ("NUL", "\u0000"), ("lone surrogate", "\ud800"), ("unicode", "é✓🤖"),
    ("path", "../../../etc/passwd"), ("ident-like", "fuzz-0001-abcdef"),
    ("lists 20 deep", _deep_list(20)), ("lists 1000 deep", _deep_list(1000)), ("lists 5000 deep", _deep_list(5000)),
    ("objects 20 deep", _deep_dict(20)), ("objects 1000 deep", _deep_dict(1000)),
]
#: What a number is replaced with, half the time (the request may still be valid: deeper paths of the engine).
NUMBERS: list[tuple[str, Any]] = [(label, v) for label, v in VALUES
                                  if (isinstance(v, int | float) and not isinstance(v, bool))
                                  or label in ("NaN", "Infinity", "-Infinity", "1e309")]
#: Unknown keys added to an object.
EXTRA_KEYS = ["unexpected", "", "\ud800", "k" * 1000, "__class__", "kind"]
#: Lengths a list is repeated to (bounds: a proposal's 1024 trials, 16 constraints, 8 gait parameters).
REPEATS = [0, 2, 9, 17, 1025, 5000]
#: JSON values of the wrong kind for any request.
WRONG_ROOTS = [b"[]", b"null", b'"x"', b"5", b"true", b"[{}]", b"NaN", b"{}", b'{"": {}}']


@dataclass(frozen=True)
class Payload:
    """One message to send: what was done to the example, and the bytes."""

    label: str
    data: bytes


#: How one node mutation changes the tree (``value`` the most often).
NODE_OPS = ["value", "value", "value", "value", "extra", "drop", "repeat", "wrap"]
#: Kinds of payload: a mutated tree (mostly), or a whole-payload mutation, or the example as it is.
FAMILIES = ["node"] * 14 + ["truncate"] * 2 + ["bytes", "wrong root", "empty", "valid"]
_PICK = st.integers(0, 2**20)


def _nth(items: list[Any], pick: int) -> Any:
    return items[pick % len(items)]


@st.composite
def _node_mutation(draw: st.DrawFn, doc: Any) -> tuple[str, Any]:
    # Every choice is drawn whatever the tree looks like (Hypothesis requires the same draws for the same
    # choices: the examples hold live lease ids and proposals sized to the job), then applied to the tree.
    op = draw(st.sampled_from(NODE_OPS))
    pick = draw(_PICK)
    label, value = draw(st.sampled_from(VALUES))
    number = draw(st.sampled_from(NUMBERS))
    prefer_number = draw(st.booleans())
    key = draw(st.sampled_from(EXTRA_KEYS))
    n = draw(st.sampled_from(REPEATS))
    wrapped = draw(st.sampled_from(["list", "object"]))
    paths = nodes(doc)
    objs = [p for p in paths if isinstance(get(doc, p), dict)]
    keyed = [(p, k) for p in objs for k in get(doc, p)]
    lists = [p for p in paths if isinstance(get(doc, p), list) and get(doc, p)]
    if op == "extra" and objs:
        path = _nth(objs, pick)
        return f"extra key {key[:12]!r} = {label} at {where(path)}", replace(doc, path, lambda o: {**o, key: value})
    if op == "drop" and keyed:
        path, gone = _nth(keyed, pick)
        return (f"without {gone!r} at {where(path)}",
                replace(doc, path, lambda o: {k: v for k, v in o.items() if k != gone}))
    if op == "repeat" and lists:
        path = _nth(lists, pick)
        return f"{n} copies of the first item at {where(path)}", replace(doc, path, lambda v: [v[0]] * n)
    path = _nth(paths, pick)
    if op == "wrap":
        return (f"wrapped in a {wrapped} at {where(path)}",
                replace(doc, path, lambda v: [v] if wrapped == "list" else {"value": v}))
    node = get(doc, path)
    is_number = isinstance(node, int | float) and not isinstance(node, bool)
    if is_number and prefer_number:
        label, value = number
    elif is_number and label == "numeric string":
        value = str(node)  # the same number as a string
    return f"{label} at {where(path)}", replace(doc, path, lambda _: value)


@st.composite
def mutated(draw: st.DrawFn, doc: Any) -> Payload:
    """One broken (now and then intact) payload built from the example tree ``doc``."""
    family = draw(st.sampled_from(FAMILIES))
    if family == "node":
        labels = []
        for _ in range(draw(st.sampled_from([1, 1, 1, 2, 3]))):
            label, doc = draw(_node_mutation(doc))
            labels.append(label)
        return Payload("; ".join(labels), dumps(doc))
    if family == "truncate":
        text = dumps(doc)
        cut = draw(_PICK) * len(text) // (2**20 + 1)
        return Payload(f"cut at byte {cut} of {len(text)}", text[:cut])
    if family == "bytes":
        return Payload("random bytes", draw(st.binary(min_size=1, max_size=512)))
    if family == "wrong root":
        root = draw(st.sampled_from(WRONG_ROOTS))
        return Payload(f"the JSON value {root.decode()}", root)
    if family == "empty":
        return Payload("empty payload", b"")
    return Payload("the valid example", dumps(doc))


def oversize(doc: Any) -> Payload:
    """The example with a string added that takes it just past :data:`MAX_MESSAGE_BYTES` (about 90 MB)."""
    base = dumps({**doc, "pad": ""}) if isinstance(doc, dict) else dumps({"pad": ""})
    pad = MAX_MESSAGE_BYTES + 1 - len(base)
    return Payload(f"{MAX_MESSAGE_BYTES + 1} bytes (over the bound)", base[:-2] + b"x" * pad + base[-2:])


# ----------------------------------------------------------------------------------------- examples


def spec_docs() -> dict[str, dict[str, Any]]:
    """Valid experiment specs as JSON trees: every algorithm, every robot."""
    budget = {"max_trials": 8, "max_interaction_s": 100.0, "stop_on_success": False}
    return {
        "random": {"name": "fuzz-random", "robot": {"name": "cartpole", "pole_length": 0.6, "dt": 0.1},
                   "task": {"name": "balance", "duration_s": 1.0},
                   "algorithm": {"kind": "random", "bounds": [[-1.0, 1.0]] * 4, "batch_size": 2},
                   "budget": budget, "seed": 3, "priority": 1, "max_attempts": 2},
        "bo": {"name": "fuzz-bo", "robot": {"name": "arm", "link_lengths": [0.5, 0.5], "target": [0.6, 0.4]},
               "task": {"name": "reach", "duration_s": 2.0, "cost_width": 0.25},
               "algorithm": {"kind": "bo", "bounds": [[-2.0, 2.0]] * 8, "initial_trials": 2, "batch_size": 2,
                             "acquisition": "ucb", "ucb_beta": 2.0},
               "budget": budget},
        "pilco": {"name": "fuzz-pilco", "robot": {"name": "cartpole"}, "task": {"name": "swingup"},
                  "algorithm": {"kind": "pilco", "n_basis": 10, "horizon_s": 2.5, "optimiser_iters": 5},
                  "budget": {"max_trials": 3}},
        "gpmpc": {"name": "fuzz-gpmpc", "robot": {"name": "cartpole"},
                  "task": {"name": "balance", "wall_x": 0.5},
                  "algorithm": {"kind": "gpmpc", "horizon": 5, "delta": 0.05, "sparse_points": 20,
                                "constraints": [{"coeffs": [1.0, 0.0, 0.0, 0.0], "upper": 0.4}]},
                  "budget": {"max_trials": 3}},
        "gait": {"name": "fuzz-gait", "robot": {"name": "biped", "dt": 0.02}, "task": {"name": "walk"},
                 "algorithm": {"kind": "random", "policy": "gait", "bounds": [[-1.0, 1.0]] * 8}},
    }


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
                                        mcap_b64=_b64(MCAP)))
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
            {"policy": {"kind": "pilco", "params": {"type": "rbf", "centres": [[0.0, 0.0, 0.0, 0.0]],
                                                    "weights": [[0.5]], "log_lengthscales": [0.0, 0.0, 0.0, 0.0]}},
             "seed": 3},
            {"policy": {"kind": "gpmpc", "model": ref, "horizon": 5, "mode": "chance", "delta": 0.05,
                        "constraints": [{"coeffs": [1.0, 0.0, 0.0, 0.0], "upper": 0.4}], "cost_width": 0.25},
             "seed": 4},
        ][:room]
        return doc | {"proposal": {"iteration": iteration, "trials": trials, "stop": False, "message": "fuzz",
                                   "expected_cost_before": 10.0, "expected_cost_after": 8.0,
                                   "diagnostics": {"nll": 1.5, "fit_s": 0.2},
                                   "predictions": {"mean": [[1.0, 2.0], [3.0, 4.0]], "note": "fuzz"},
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


def fuzz_one(target: Target, draw: Callable[[st.SearchStrategy[Any]], Any], name: str | None = None) -> Answer:
    """Draw one fuzz message (an endpoint unless ``name`` is given, one of its examples, a mutation of it),
    send it and return the answer; ``draw`` is Hypothesis's ``data.draw``."""
    if name is None:
        name = draw(st.sampled_from(list(ENDPOINTS)))
    variant = draw(st.sampled_from(target.variants(name)))
    payload = draw(mutated(target.example(name, variant)))
    answer = target.send(name, payload)
    target.observe(name, variant, answer)
    return answer
