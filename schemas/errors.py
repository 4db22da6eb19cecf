"""The small error hierarchy shared by the SDK, CLI, daemon and workers.

Errors cross the wire as :class:`schemas.messages.ErrorReply` (a code and a readable message);
:func:`error_from_code` turns one back into the matching exception on the client side.
"""

from __future__ import annotations


class GplabError(Exception):
    """Base class of every gplab error.

    ``retryable`` says whether the same request may succeed when sent again unchanged (the orchestrator
    was away, busy or could not commit): workers and the SDK retry those with back-off, and only those.
    """

    code = "error"
    retryable = False


class SpecError(GplabError):
    """A spec or message failed validation; the message names the field and what was expected."""

    code = "invalid"


class NotFoundError(GplabError):
    """The experiment, trial or worker does not exist."""

    code = "not_found"


class StaleLeaseError(GplabError):
    """A renewal or completion carried a lease id that is no longer current."""

    code = "stale_lease"


class ConflictError(GplabError):
    """The request is valid but conflicts with the current state (e.g. cancel of a finished run)."""

    code = "conflict"


class ForbiddenError(GplabError):
    """The caller's identity may not do this (cancel an experiment another identity submitted)."""

    code = "forbidden"


class UnavailableError(GplabError):
    """The orchestrator did not answer (not running, or unreachable on this endpoint)."""

    code = "unavailable"
    retryable = True


class UnreadableError(GplabError):
    """Stored rows that no longer validate (a damaged or hand-edited database): refused, never a crash."""

    code = "unreadable"


class BusyError(GplabError):
    """A bound was reached (requests waiting, parked polls, running experiments); try again later."""

    code = "busy"
    retryable = True


class InternalError(GplabError):
    """The orchestrator could not commit the request (nothing of it was kept); send it again."""

    code = "internal"
    retryable = True


class StorageFullError(GplabError):
    """The orchestrator's disk is full: nothing was stored, leasing is paused until space returns."""

    code = "storage_full"
    retryable = True


class TooLargeError(GplabError):
    """A message or artifact exceeds the configured size bound."""

    code = "too_large"


_BY_CODE: dict[str, type[GplabError]] = {
    cls.code: cls
    for cls in (GplabError, SpecError, NotFoundError, StaleLeaseError, ConflictError, ForbiddenError, UnavailableError,
                TooLargeError, BusyError, InternalError, StorageFullError, UnreadableError)
}


def error_from_code(code: str, message: str) -> GplabError:
    """Rebuild the exception for an error code received from the wire."""
    return _BY_CODE.get(code, GplabError)(message)
