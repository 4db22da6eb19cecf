"""Fuzzing at the bounds: every constrained field of a message, read from its pydantic model, set at its bound
and just beyond (see :mod:`benchmarks.fuzzing`).

:func:`bounds` walks a valid example tree beside its model and lists each :class:`Bound` the model sets on a
node the tree holds: a length cap (``max_length``, ``min_length``: strings, lists, maps) or a number's limit
(``ge``, ``gt``, ``le``, ``lt``). The bounds come from the models themselves, so the fuzz follows the caps as
they change. :func:`at_bound` gives the tree with one node set exactly at its bound (a string or list of
exactly the cap's length, a number equal to a closed limit or just inside an open one) or just beyond it;
:func:`bound_errors` says which of a validation's errors are that bound's. At the bound the bound itself
never refuses (another rule may: a list at its cap whose length no longer matches another field);
just beyond it the model refuses, naming the field. :func:`bounded` is the Hypothesis strategy of one such
payload (used by :func:`~benchmarks.fuzzing.target.fuzz_one`); :func:`uncapped` lists the string, list and
map fields of a model that have no length cap (a test keeps it empty).
"""

from __future__ import annotations

import json
import math
import types
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal, Union, get_args, get_origin

from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from benchmarks.fuzzing.payloads import JsonPath, Payload, dumps, get, nodes, replace, where

Side = Literal["at", "beyond"]
#: pydantic's error types of a length or number bound.
BOUND_ERRORS = frozenset({"too_long", "too_short", "string_too_long", "string_too_short", "greater_than",
                          "greater_than_equal", "less_than", "less_than_equal"})
_LIMITS = ("max_length", "min_length", "ge", "gt", "le", "lt")
#: Fields whose bound takes long to answer at a real orchestrator: a lease request at its longest wait parks 60 s.
SLOW = frozenset({"LeaseRequest.wait_s"})


@dataclass(frozen=True)
class Bound:
    """One bound on one node of an example tree.

    Attributes:
        path: Where the node is in the tree.
        field: The model's field, ``Model.field`` (for the labels).
        limit: ``max_length``, ``min_length``, ``ge``, ``gt``, ``le`` or ``lt``.
        value: The bound's value.
        fill: What a list of records grows with: its first record with every field it can do without left
            out (a list at a cap of 100,000 records validates in a second rather than a minute); ``None``:
            copies of its last entry.
    """

    path: JsonPath
    field: str
    limit: str
    value: int | float
    fill: Any = field(default=None, compare=False, hash=False)

    def describe(self, side: Side) -> str:
        return f"{where(self.path)} ({self.field}) {side} its {self.limit} {self.value}"


def _limits(meta: list[Any]) -> dict[str, Any]:
    """The length and number limits among a field's metadata (annotated-types, StringConstraints, FieldInfo)."""
    out: dict[str, Any] = {}
    for m in meta:
        if isinstance(m, FieldInfo):
            out |= _limits(list(m.metadata))
            continue
        for name in _LIMITS:
            v = getattr(m, name, None)
            if isinstance(v, int | float) and not isinstance(v, bool):
                out[name] = v
    return out


def _arm(tp: Any, value: Any) -> tuple[Any, list[Any]] | None:
    """The arm of a (possibly annotated, possibly union) type that ``value`` is, with its metadata."""
    meta: list[Any] = []
    while get_origin(tp) is Annotated:
        tp, *more = get_args(tp)
        meta += more
    if get_origin(tp) in (Union, types.UnionType):
        for a in get_args(tp):
            found = _arm(a, value)
            if found is not None:
                return found[0], meta + found[1]
        return None
    origin = get_origin(tp) or tp
    if origin is Literal or tp is Any:
        return None
    if isinstance(origin, type) and issubclass(origin, BaseModel):
        return (tp, meta) if isinstance(value, origin) else None
    if isinstance(value, bool):
        return (tp, meta) if origin is bool else None
    if isinstance(value, int | float):
        return (tp, meta) if origin in (int, float) else None
    if isinstance(value, str):
        return (tp, meta) if origin is str else None
    if isinstance(value, list | tuple):
        return (tp, meta) if origin in (list, tuple) else None
    if isinstance(value, dict):
        return (tp, meta) if origin is dict else None
    return None


def _walk(tp: Any, meta: list[Any], value: Any, node: Any, path: JsonPath, field: str, out: list[Bound]) -> None:
    found = _arm(tp, value)
    if found is None:
        return
    tp, more = found
    limits = _limits(meta + more)
    if isinstance(value, BaseModel):
        if not isinstance(node, dict):
            return
        for name, info in type(value).model_fields.items():
            if name in node:
                owner = next(c for c in type(value).__mro__ if name in getattr(c, "__annotations__", {}))
                _walk(info.annotation, list(info.metadata), getattr(value, name), node[name], (*path, name),
                      f"{owner.__name__}.{name}", out)
        return
    if isinstance(value, bool):
        return
    fill = _minimal(type(value[0]), node[0]) if isinstance(value, list) and value and isinstance(
        value[0], BaseModel) and isinstance(node, list) else None
    for limit, bound in limits.items():
        is_length = limit.endswith("_length")
        if is_length == isinstance(value, str | list | tuple | dict):
            out.append(Bound(path, field, limit, bound, fill))
    args = get_args(tp)
    if isinstance(value, list) and value and isinstance(node, list) and args:
        records = isinstance(value[0], BaseModel)  # each record of a short list (each task of a card); else the first
        for i in range(min(len(value), 16) if records else 1):
            _walk(args[0], [], value[i], node[i], (*path, i), field + "[]", out)
    elif isinstance(value, tuple) and isinstance(node, list) and args:
        items = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
        for i, (t, v) in enumerate(zip(items, value, strict=False)):
            _walk(t, [], v, node[i], (*path, i), f"{field}[{i}]", out)
    elif isinstance(value, dict) and value and isinstance(node, dict) and len(args) == 2:
        key = next(iter(value))
        if key in node:
            _walk(args[1], [], value[key], node[key], (*path, key), field + "{}", out)


def _valid(model: type[BaseModel], doc: Any) -> bool:
    try:
        model.model_validate_json(json.dumps(doc))
    except ValidationError:
        return False
    return True


def _minimal(model: type[BaseModel], doc: Any) -> Any:
    """``doc`` (a valid ``model``) without each key it validates without and with each list it validates
    empty emptied, at any depth."""
    out = doc
    for path in nodes(doc)[1:]:
        try:
            node = get(out, path)
        except (KeyError, IndexError, TypeError):  # under a key already dropped or a list already emptied
            continue
        parent, key = path[:-1], path[-1]
        if isinstance(key, str):
            trial = replace(out, parent, lambda o, k=key: {n: v for n, v in o.items() if n != k})
            if _valid(model, trial):
                out = trial
                continue
        if isinstance(node, list) and node:
            trial = replace(out, path, lambda _: [])
            if _valid(model, trial):
                out = trial
    return out


def bounds(model: type[BaseModel], doc: Any) -> list[Bound]:
    """Every length and number bound ``model`` sets on a node of the valid example tree ``doc``.

    Raises:
        ValidationError: ``doc`` is not a valid ``model``.
    """
    value = model.model_validate_json(dumps(doc))
    out: list[Bound] = []
    _walk(model, [], value, doc, (), model.__name__, out)
    return out


def _resized(node: Any, n: int, fill: Any = None) -> Any:
    """``node`` (a string, a list or a map) at length ``n``: cut, or grown with ``fill`` or copies of what it holds."""
    if isinstance(node, str):
        seed = node or "a"
        return (seed * (n // len(seed) + 1))[:n]
    if isinstance(node, list):
        return node[:n] if n <= len(node) else node + [node[-1] if fill is None else fill] * (n - len(node))
    items = list(node.items())[:n]
    fill = items[-1][1] if items else (next(iter(node.values())) if node else 0)
    width = len(str(n))
    items += [(f"k{i:0{width}d}", fill) for i in range(n - len(items))]
    return dict(items)


def _number(node: Any, b: Bound, side: Side) -> int | float:
    """A number at the bound (closed: the bound; open: just inside) or just beyond it."""
    upper = b.limit in ("le", "lt")
    closed = b.limit in ("ge", "le")
    out = 1.0 if upper else -1.0  # the direction out of the allowed range
    if isinstance(node, int) and isinstance(b.value, int):
        if side == "at":
            return b.value if closed else b.value - int(out)
        return b.value + int(out) if closed else b.value
    v = float(b.value)
    if side == "at":
        return v if closed else math.nextafter(v, -out * math.inf)
    return math.nextafter(v, out * math.inf) if closed else v


def possible(doc: Any, b: Bound, side: Side) -> bool:
    """Whether the tree can be set at (or beyond) ``b``: a list or map needs an entry to copy; no length below 0."""
    node = get(doc, b.path)
    if b.limit.endswith("_length"):
        n = _length(b, side)
        return n >= 0 and (n <= len(node) or isinstance(node, str) or len(node) > 0)
    return True


def _length(b: Bound, side: Side) -> int:
    return int(b.value) + (0 if side == "at" else (1 if b.limit == "max_length" else -1))


def at_bound(doc: Any, b: Bound, side: Side) -> Any:
    """The tree with the node of ``b`` set at its bound or just beyond it (plain JSON: ``json.dumps`` writes it)."""
    if b.limit.endswith("_length"):
        return replace(doc, b.path, lambda node: _resized(node, _length(b, side), b.fill))
    return replace(doc, b.path, lambda node: _number(node, b, side))


def _within(loc: tuple[Any, ...], path: JsonPath) -> bool:
    """Whether an error's location is the node at ``path`` (pydantic adds union tags and validator names)."""
    it = iter(loc)
    return all(any(str(part) == str(p) for part in it) for p in path) and str(loc[-1]) == str(path[-1])


#: What pydantic's messages of a bound say (a validator that wraps its fields' errors keeps them).
BOUND_WORDS = ("should be greater than", "should be less than", "should have at most", "should have at least")


def _names(loc: tuple[Any, ...], path: JsonPath) -> bool:
    """Whether ``loc`` leads to the node at ``path`` (a wrapping validator's error, one level or more up)."""
    it = iter(loc)
    head = [p for p in path if all(str(x) != str(p) for x in loc)]
    return all(any(str(part) == str(p) for part in it) for p in path if p not in head)


def bound_errors(e: ValidationError, b: Bound) -> list[str]:
    """The errors of a validation that are ``b``'s: a bound's error type at the bound's node, or the error of a
    validator that wraps its fields' errors (a PILCO policy's params) naming the node's field and a bound."""
    named = max((i for i, p in enumerate(b.path) if isinstance(p, str)), default=0)
    last = ".".join(map(str, b.path[named:]))  # the field and the indices below it, as the wrapped error says
    return [f"{'.'.join(map(str, err['loc']))}: {err['msg']}" for err in e.errors()
            if err["loc"] and ((err["type"] in BOUND_ERRORS and _within(tuple(err["loc"]), b.path))
                               or (err["type"] == "value_error" and _names(tuple(err["loc"]), b.path)
                                   and f"{last}: " in err["msg"] and any(w in err["msg"] for w in BOUND_WORDS)))]


@st.composite
def bounded(draw: st.DrawFn, model: type[BaseModel], doc: Any, slow: frozenset[str] = frozenset()) -> Payload:
    """One payload with one bounded node of ``doc`` (a valid ``model``, every field it fills in written out) at
    its bound or just beyond; the example as it is when it has no bound to try (``{}`` of a status request).
    The fields named in ``slow`` (``Model.field``) are tried just beyond their bounds only (:data:`SLOW`)."""
    # The same draws whatever the tree holds (the examples hold live leases and proposals sized to the job):
    # Hypothesis requires it. Then the choice is applied to the bounds this tree has.
    pick = draw(st.integers(0, 2**20))
    doc = model.model_validate_json(dumps(doc)).model_dump(mode="json")
    sides: tuple[Side, Side] = ("at", "beyond")
    options = [(b, s) for b in bounds(model, doc) for s in sides
               if possible(doc, b, s) and not (s == "at" and b.field in slow)]
    if not options:
        return Payload("the valid example (no bound to try)", dumps(doc))
    b, side = options[pick % len(options)]
    return Payload(b.describe(side), json.dumps(at_bound(doc, b, side)).encode())


def uncapped(model: type[BaseModel]) -> list[str]:
    """The string, list, map and bytes fields (at any depth, map keys too) of ``model`` without a length cap."""
    out: list[str] = []
    seen: set[type[BaseModel]] = set()

    def walk(tp: Any, meta: list[Any], path: str) -> None:
        while get_origin(tp) is Annotated:
            tp, *more = get_args(tp)
            meta = meta + more
        origin = get_origin(tp)
        if origin in (Union, types.UnionType):
            for a in get_args(tp):
                walk(a, meta, path)
            return
        if origin is Literal or tp is type(None) or tp is Any:
            return
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            if tp not in seen:
                seen.add(tp)
                for name, info in tp.model_fields.items():
                    walk(info.annotation, list(info.metadata), f"{tp.__name__}.{name}")
            return
        capped = "max_length" in _limits(meta)
        if tp in (str, bytes):
            if not capped:
                out.append(path)
        elif origin in (list, set, frozenset, dict) or (origin is tuple and get_args(tp)[-1:] == (Ellipsis,)):
            if not capped:
                out.append(path)
            args = get_args(tp)
            if origin is dict:
                walk(args[0], [], path + "{key}")
                walk(args[1], [], path + "{}")
            else:
                walk(args[0], [], path + "[]")
        elif origin is tuple:
            for a in get_args(tp):
                walk(a, [], path + "()")

    walk(model, [], model.__name__)
    return out
