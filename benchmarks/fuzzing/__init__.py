"""Fuzzing the orchestrator's endpoints: valid example requests, Hypothesis strategies that break them, and
the checks that every answer is a valid reply or a clear refusal (ARCHITECTURE.md section 4: "no message
can take the lab down").

Run at full size by ``benchmarks/fuzz.py`` (a real orchestrator process, 10,000 messages by default) and
small by ``tests/orchestrator/server/test_fuzz.py`` (an in-process daemon, a few hundred messages). It lives
here, not under ``tests/``, because the benchmark uses it and benchmarks import nothing from ``tests/``; nor
in the package proper, since it needs Hypothesis (a dev extra) and is no part of the lab.

Modules: ``payloads`` (JSON trees, the mutating strategy, valid specs), ``bounds`` (every length and
number bound of a message, read from its model, and the strategy that sets one at its bound or just
beyond) and ``target`` (the orchestrator seen through one session, its valid examples, the answer checks).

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
* :func:`bounded` sets one field of an example at its bound or just beyond it: the bounds
  (:func:`bounds`: ``max_length``, ``min_length``, ``ge``, ``gt``, ``le``, ``lt``) are read from the
  pydantic models, so the fuzz follows the caps; :func:`fuzz_one` draws a fifth of its messages so.
* :meth:`Target.send` sends one payload with :func:`orchestrator.client.bus.query` and classifies the
  answer (:class:`Answer`): a reply that decodes with the endpoint's reply model, a refusal with one of
  :data:`REFUSAL_CODES` and a message, or a failure (code ``error``/``internal``, no answer, a reply
  that does not decode).
* :func:`status_answers` and :func:`reopen_problems` are the checks after a batch: the orchestrator still
  answers, and its database reopens (:class:`~orchestrator.server.store.Store` + ``Engine``) with no
  exception, no experiment quarantined and every experiment readable.
"""


from benchmarks.fuzzing.bounds import SLOW, Bound, at_bound, bound_errors, bounded, bounds, possible, uncapped
from benchmarks.fuzzing.payloads import Payload, Raw, dumps, get, mutated, nodes, oversize, spec_docs, where
from benchmarks.fuzzing.target import (
    FUZZ_LEARNER,
    FUZZ_SIM,
    REFUSAL_CODES,
    Answer,
    Target,
    fuzz_one,
    reopen_problems,
    request_model,
    status_answers,
)

__all__ = ["FUZZ_LEARNER", "FUZZ_SIM", "REFUSAL_CODES", "SLOW", "Answer", "Bound", "Payload", "Raw", "Target",
           "at_bound", "bound_errors", "bounded", "bounds", "dumps", "fuzz_one", "get", "mutated", "nodes", "oversize",
           "possible", "reopen_problems", "request_model", "spec_docs", "status_answers", "uncapped", "where"]
