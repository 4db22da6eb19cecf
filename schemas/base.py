"""Base model of the contract: strict pydantic models shared by every process, and bounded field types.

Every spec, message and record in gplab derives from :class:`Model`: unknown fields are refused
(``extra="forbid"``), so a typo in a spec is an error rather than a silent default, and every float
must be finite (``allow_inf_nan=False``): a ``NaN`` or ``Infinity`` anywhere in a message is refused
with the field's name, so nothing non-finite is ever stored. :func:`finite_json` checks a JSON value
for finite numbers, bounded depth and size (a proposal's predictions are checked with it once typed, as a
bound on their size). Identifiers on the wire are :data:`Ident` (bounded, a safe alphabet); human-readable text
is :data:`Text` (cut at :data:`MAX_TEXT` characters rather than refused, so a long error message
never costs a trial its result).

Every string, list and map of every message has a length cap (a test walks every model and fails on a
field without one), chosen generous for real use and far below what would cost the orchestrator memory:

* :data:`MAX_NAME` (64) characters: names (robot, algorithm, state, model, experiment names; error codes);
* :data:`MAX_ID` (128): identifiers; :data:`MAX_TEXT` (4096): free text (cut, not refused);
* :data:`MAX_PATH` (4096): a path or host name an orchestrator reply carries;
* :data:`MAX_DIM` (4096) entries: one dimension of a vector or matrix (states, actions, parameters, basis
  functions, search bounds), the keys of a map (diagnostics, a start distribution, a variant's overrides);
* :data:`MAX_STEPS` (100,000): a sequence over time or over candidates (a predicted trajectory's steps: a
  600 s task at a 6 ms control period; the learners predict a few hundred);
* :data:`MAX_RECORDS` (100,000): records of a reply or job (trials, proposals, experiments, workers, models:
  an experiment runs at most 100,000 trials);
* base64 artifacts: their own bounds (``MAX_ARTIFACT_BYTES``, ``MAX_MODEL_BYTES``) in base64 characters.

The bytes of a whole message stay bounded by :data:`schemas.messages.MAX_MESSAGE_BYTES`; the caps bound
what one field may hold within it (what is stored and served again: a 5 MB worker name stored 20 times
made a 105 MB ``workers`` reply).
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any

from annotated_types import MaxLen
from pydantic import BaseModel, BeforeValidator, ConfigDict, StringConstraints

SCHEMA_VERSION = 1
#: Longest identifier (experiment, worker, lease id).
MAX_ID = 128
#: Longest free text (messages, reasons); longer text is cut.
MAX_TEXT = 4096
#: Longest name (robot, algorithm, state, model, experiment names; error codes).
MAX_NAME = 64
#: Longest path or host name a message carries.
MAX_PATH = 4096
#: Most entries along one dimension of a vector or matrix, and most keys of a map.
MAX_DIM = 4096
#: Most steps of a sequence over time (a predicted trajectory).
MAX_STEPS = 100_000
#: Most records in one reply or job (trials, proposals, experiments, workers, models).
MAX_RECORDS = 100_000
#: Deepest nesting of free-form JSON values.
MAX_JSON_DEPTH = 16
#: Most numbers and strings in one free-form JSON value.
MAX_JSON_ITEMS = 2_000_000

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def check_name(value: str, what: str = "name") -> str:
    """Return ``value`` if it is a safe key chunk (letters, digits, ``_.-``, at most 64), else raise.

    The names that become a chunk of a Zenoh key (:mod:`schemas.keys`) or of a path: a lab, an identity, a
    worker or experiment id, a model name.
    """
    if not _NAME.match(value):
        raise ValueError(
            f"{what} {value!r} is not allowed: use 1-64 letters, digits, '_', '.', '-', "
            "starting with a letter or digit"
        )
    return value


class Model(BaseModel):
    """Strict base model: unknown fields and non-finite floats are refused, values validated on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, protected_namespaces=(),
                              allow_inf_nan=False)


def _cut(value: Any) -> Any:
    if isinstance(value, str) and len(value) > MAX_TEXT:
        return value[: MAX_TEXT - 15] + " ... (cut)"
    return value


#: An identifier: 1-128 characters of letters, digits and ``_ . - : @``, starting with a letter or digit.
Ident = Annotated[str, StringConstraints(min_length=1, max_length=MAX_ID, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:@-]*$")]
#: Human-readable text, cut at :data:`MAX_TEXT` characters.
Text = Annotated[str, BeforeValidator(_cut), StringConstraints(max_length=MAX_TEXT)]
#: A name of at most :data:`MAX_NAME` characters (its alphabet checked where it becomes a key or path).
Name = Annotated[str, StringConstraints(max_length=MAX_NAME)]
#: A path or host name of at most :data:`MAX_PATH` characters.
PathText = Annotated[str, StringConstraints(max_length=MAX_PATH)]
#: A vector along one dimension: at most :data:`MAX_DIM` numbers.
Vector = Annotated[list[float], MaxLen(MAX_DIM)]
#: A matrix: at most :data:`MAX_DIM` rows of at most :data:`MAX_DIM` numbers.
Matrix = Annotated[list[Vector], MaxLen(MAX_DIM)]
#: Indices into one dimension: at most :data:`MAX_DIM`.
Indices = Annotated[list[int], MaxLen(MAX_DIM)]


def finite_json(value: Any, what: str = "value", max_depth: int = MAX_JSON_DEPTH) -> Any:
    """Check a free-form JSON value: finite numbers only, nesting within ``max_depth``, bounded size.

    Returns:
        ``value`` unchanged.

    Raises:
        ValueError: naming the path of the first offending entry.
    """
    count = 0
    stack: list[tuple[Any, str, int]] = [(value, what, 0)]
    while stack:
        v, path, depth = stack.pop()
        count += 1
        if count > MAX_JSON_ITEMS:
            raise ValueError(f"{what} holds more than {MAX_JSON_ITEMS} entries")
        if isinstance(v, bool) or v is None or isinstance(v, str):
            continue
        if isinstance(v, int | float):
            if not math.isfinite(v):
                raise ValueError(f"{path} must be a finite number, got {v}")
            continue
        if depth >= max_depth:
            raise ValueError(f"{path} nests deeper than {max_depth} levels")
        if isinstance(v, dict):
            stack.extend((item, f"{path}.{k}", depth + 1) for k, item in v.items())
        elif isinstance(v, list | tuple):
            stack.extend((item, f"{path}[{i}]", depth + 1) for i, item in enumerate(v))
        else:
            raise ValueError(f"{path} is a {type(v).__name__}, not a JSON value")
    return value
