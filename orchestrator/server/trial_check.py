"""The trial file's check at the orchestrator: nothing the learner cannot read is stored (step 4 of the loop).

Where it sits: in the file receiver (:mod:`orchestrator.server.receiver`), on its own thread, between a
completion's decoding and the write of its trial file under ``incoming/``: a file that fails is refused
there with the reasons and nothing is written; the engine never sees it. The engine writes a file itself
only when the receiver checked it and could not write it (a full disk); every other completion the receiver
passes on as it came (it does not decode, bad base64, over the size bound) the engine refuses. So no file is
stored unchecked, and the check (tens of microseconds per step record, mostly the MCAP reader) never runs on
the engine thread. The check is the contract's (:func:`schemas.trial_file.check_trial_file`: every step record
decodes, every number finite and within :mod:`schemas.magnitudes`, the records agree with the completion's
result); this module only says which completions carry a file to check and how a refusal reads. Pure: no
I/O, no bus, no store.
"""

from __future__ import annotations

from schemas.messages import Completion
from schemas.trial_file import check_trial_file as check_records


def check_trial_file(data: bytes, completion: Completion) -> list[str]:
    """Why ``data``, the trial file of ``completion``, may not be stored (empty: it may).

    Only a rollout's ``done`` completion with a result stores its file; any other completion's file is not
    stored (the engine refuses it or ignores the file), so it is not checked here.

    Args:
        data: The decoded ``mcap_b64``.
        completion: The completion carrying it (its ``result`` is what the engine checks and stores).

    Returns:
        One reason per problem, each naming the record and field.
    """
    if completion.outcome != "done" or completion.result is None:
        return []
    return check_records(data, completion.result)


def refusal(reasons: list[str]) -> str:
    """The message of a refused trial file: what was refused, that nothing was stored, and why."""
    return "mcap_b64: the trial file is refused, nothing was stored: " + "; ".join(reasons)
