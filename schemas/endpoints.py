"""The typed endpoint table: which request model each orchestrator queryable takes and what it answers.

Where it sits: every request/reply on the bus (steps 1, 3-6 of the loop). The daemon dispatches a
query through :data:`ENDPOINTS` (decode the request, run the handler, :func:`encode` the reply); the
client layer (:func:`orchestrator.client.bus.call`) sends a typed request to an :class:`Endpoint` and
gets the typed reply back. Each endpoint is named here once: the key space (:mod:`schemas.keys`) takes
its lists of endpoints from this table (:data:`schemas.keys.ORCH_ENDPOINTS`, and by :attr:`Endpoint.binding`
the endpoints whose key ends in the caller's identity), the daemon binds a handler to each endpoint
object, and the access rules name the endpoints a role reads through these objects. The key of each
endpoint is ``gplab/<lab>/orch/<name>`` (:func:`schemas.keys.orch`).

A refusal travels as an error reply holding an :class:`~schemas.messages.ErrorReply`, never as a
reply of the endpoint's type.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, Literal, TypeVar

from pydantic import BaseModel, ValidationError

from schemas.errors import SpecError, TooLargeError
from schemas.messages import (
    MAX_MESSAGE_BYTES,
    CancelRequest,
    Completion,
    CompletionReply,
    LeaseReply,
    LeaseRequest,
    ModelDataRequest,
    ModelsReply,
    ModelsRequest,
    RenewReply,
    RenewRequest,
    StatusReply,
    StatusRequest,
    SubmitReply,
    SubmitRequest,
    TrialDataRequest,
    TrialsReply,
    TrialsRequest,
    WorkersReply,
    WorkersRequest,
)
from schemas.specs import format_validation_error, spec_from_data

M = TypeVar("M", bound=BaseModel)
Req = TypeVar("Req", bound=BaseModel)
Rep = TypeVar("Rep", bound=BaseModel | bytes)


def encode(message: BaseModel) -> bytes:
    """The wire form of a message: its JSON, UTF-8 (the one place messages are encoded)."""
    return message.model_dump_json().encode()


def parse(model: type[M], data: bytes) -> M:
    """Validate JSON bytes into ``model``.

    Raises:
        SpecError: naming each offending field and what was expected.
    """
    try:
        return model.model_validate_json(data)
    except ValidationError as e:
        raise SpecError(f"invalid {model.__name__}: " + format_validation_error(e).replace("\n", "; ")) from None


def decode_json(data: bytes) -> object:
    """Parse JSON bytes, with a readable error.

    Raises:
        SpecError: the bytes are not UTF-8 JSON.
    """
    try:
        return json.loads(data)
    except (ValueError, RecursionError) as e:  # ValueError: also a number of more than 4300 digits
        raise SpecError(f"payload is not valid JSON: {e}") from None


def decode_submit(data: bytes) -> SubmitRequest:
    """A submit: ``{"spec": ..., "request_id": ...}`` or a bare spec (clients before request ids).

    The spec is refused with one line per offending field (the CLI prints them as they are).
    """
    raw = decode_json(data)
    if isinstance(raw, dict) and "spec" in raw and set(raw) <= {"spec", "request_id"}:
        request_id = raw.get("request_id")
        try:
            return SubmitRequest(spec=spec_from_data(raw["spec"]), request_id=request_id)
        except ValidationError as e:
            raise SpecError("invalid submit: " + format_validation_error(e).replace("\n", "; ")) from None
    return SubmitRequest(spec=spec_from_data(raw))


@dataclass(frozen=True)
class Endpoint(Generic[Req, Rep]):
    """One orchestrator queryable: its name (the last part of its key) and its message types.

    Attributes:
        name: ``submit``, ``status``, ... (see :data:`ENDPOINTS`).
        request: The request model.
        reply: The reply model, or ``bytes`` for a raw payload (a trial's MCAP file).
        doc: What it does, in a line.
        decoder: Builds the request from its bytes when the plain model validation is not the one
            (the spec's readable multi-line refusal); ``None``: :func:`parse`.
        binding: ``lease``: an endpoint of a lease, bound to the identity that took it; ``owner``: it acts on
            an experiment as its owner (the identity that submitted it); either way its key ends in the
            caller's identity (:func:`schemas.keys.orch_as`). ``None``: answered on its exact key.
    """

    name: str
    request: type[Req]
    reply: type[Rep]
    doc: str
    decoder: Callable[[bytes], Req] | None = None
    binding: Literal["lease", "owner"] | None = None

    def decode_request(self, data: bytes) -> Req:
        """The request from its wire bytes; an empty payload is ``{}`` (every field at its default).

        Raises:
            TooLargeError: more than :data:`~schemas.messages.MAX_MESSAGE_BYTES`.
            SpecError: not a valid request.
        """
        if len(data) > MAX_MESSAGE_BYTES:
            raise TooLargeError(f"message of {len(data)} bytes exceeds the bound of {MAX_MESSAGE_BYTES}")
        data = data or b"{}"
        return self.decoder(data) if self.decoder is not None else parse(self.request, data)

    def decode_reply(self, data: bytes) -> Rep:
        """The reply from its wire bytes.

        Raises:
            SpecError: not a valid reply (a peer speaking another version).
        """
        if self.reply is bytes:
            return data  # type: ignore[return-value]  # Rep is bytes here
        reply: Any = parse(self.reply, data)  # type: ignore[type-var]  # a model, not bytes
        return reply  # type: ignore[no-any-return]


SUBMIT = Endpoint("submit", SubmitRequest, SubmitReply, "store a spec and start its experiment",
                  decoder=decode_submit, binding="owner")
STATUS = Endpoint("status", StatusRequest, StatusReply, "one experiment's status, or every experiment's")
TRIALS = Endpoint("trials", TrialsRequest, TrialsReply, "one experiment's trials and proposals")
CANCEL = Endpoint("cancel", CancelRequest, StatusReply, "cancel an experiment; answers its final status",
                  binding="owner")
WORKERS = Endpoint("workers", WorkersRequest, WorkersReply, "workers and learners, alive / busy / idle")
LEASE = Endpoint("lease", LeaseRequest, LeaseReply, "lease the next job (long poll)", binding="lease")
RENEW = Endpoint("renew", RenewRequest, RenewReply, "renew a lease; tells a worker its job was cancelled",
                 binding="lease")
COMPLETE = Endpoint("complete", Completion, CompletionReply, "finish a lease (exactly once); may lease the next",
                    binding="lease")
TRIAL_DATA = Endpoint("trial-data", TrialDataRequest, bytes, "one trial's recorded MCAP file")
MODEL_DATA = Endpoint("model-data", ModelDataRequest, bytes, "a model artifact a learn iteration stored")
MODELS = Endpoint("models", ModelsRequest, ModelsReply, "the named models: who holds each, the artifact it names")

#: Every endpoint by name (the one list of them: :data:`schemas.keys.ORCH_ENDPOINTS` is its names).
ENDPOINTS: dict[str, Endpoint[Any, Any]] = {
    e.name: e for e in (SUBMIT, STATUS, TRIALS, CANCEL, WORKERS, LEASE, RENEW, COMPLETE, TRIAL_DATA, MODEL_DATA,
                        MODELS)
}
