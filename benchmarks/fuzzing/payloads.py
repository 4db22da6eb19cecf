"""Fuzzing payloads: JSON trees, the Hypothesis strategy that breaks an example, and valid experiment specs
(see :mod:`benchmarks.fuzzing`)."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hypothesis import strategies as st

from schemas.messages import (
    MAX_MESSAGE_BYTES,
)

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
