"""Base model of the contract: strict pydantic models shared by every process, and bounded field types.

Every spec, message and record in gplab derives from :class:`Model`: unknown fields are refused
(``extra="forbid"``), so a typo in a spec is an error rather than a silent default, and every float
must be finite (``allow_inf_nan=False``): a ``NaN`` or ``Infinity`` anywhere in a message is refused
with the field's name, so nothing non-finite is ever stored. :func:`finite_json` checks a JSON value
for finite numbers, bounded depth and size (a proposal's predictions are checked with it once typed, as a
bound on their size). Identifiers on the wire are :data:`Ident` (bounded, a safe alphabet); human-readable text
is :data:`Text` (cut at :data:`MAX_TEXT` characters rather than refused, so a long error message
never costs a trial its result).
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, StringConstraints

SCHEMA_VERSION = 1
#: Longest identifier (experiment, worker, lease id).
MAX_ID = 128
#: Longest free text (messages, reasons); longer text is cut.
MAX_TEXT = 4096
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
Text = Annotated[str, BeforeValidator(_cut)]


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
