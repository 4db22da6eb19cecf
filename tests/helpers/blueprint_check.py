"""Check a blueprint against a real recording: every view shows something on the timeline it opens on.

Rerun 0.41 views follow the one global timeline of the time panel, so a view whose entities only have data
on another timeline (or only on ``log_time``) opens empty. :func:`empty_views` walks the blueprint's
containers and, for each view, looks for an entity its contents select that carries the kind of data
the view draws, either static or on ``timeline``.
"""

from __future__ import annotations

from collections.abc import Iterator

import rerun.blueprint as rrb

from tests.helpers.rrd import Row

#: The component (``Archetype:field``) prefixes each kind of view draws; ``None``: anything.
DRAWS: dict[type, tuple[str, ...] | None] = {
    rrb.TimeSeriesView: ("Scalars:",),
    rrb.BarChartView: ("BarChart:",),
    rrb.TextDocumentView: ("TextDocument:",),
    rrb.TextLogView: ("TextLog:",),
    rrb.Spatial2DView: ("LineStrips2D:", "Points2D:", "EncodedImage:", "Image:"),
    rrb.Spatial3DView: None,
}


def walk(node: rrb.Container | rrb.View, tab: str = "") -> Iterator[tuple[str, rrb.View]]:
    """``(tab name, view)`` for every view under ``node``."""
    if isinstance(node, rrb.View):
        yield tab, node
        return
    for child in node.contents:
        yield from walk(child, str(child.name or "") if isinstance(node, rrb.Tabs) else tab)


def selected(view: rrb.View, entity: str) -> bool:
    """Whether ``view``'s contents (``$origin/**`` or explicit paths, optionally ending in ``/**``) take ``entity``."""
    origin = "/" + str(view.origin).strip("/")
    exprs = [view.contents] if isinstance(view.contents, str) else list(view.contents)
    for expr in exprs:
        expr = str(expr).replace("$origin", origin)
        expr = expr if expr.startswith("/") else "/" + expr
        if expr.endswith("/**"):
            base = expr[:-3].rstrip("/")
            if entity == base or entity.startswith(base + "/") or base == "":
                return True
        elif entity == expr:
            return True
    return False


def shows(rows: list[Row], prefixes: tuple[str, ...] | None, timeline: str) -> bool:
    """Whether any row is static or on ``timeline`` and has a non-empty component the view draws."""
    for r in rows:
        if not (r.static or timeline in r.times):
            continue
        for name, value in r.values.items():
            if value is None or (isinstance(value, list) and not value):
                continue
            if prefixes is None or name.startswith(prefixes):
                return True
    return False


def empty_views(blueprint: rrb.Blueprint, rows: dict[str, list[Row]], timeline: str) -> list[str]:
    """``"tab / view name (origin)"`` of each view that would open empty on ``timeline``."""
    root = blueprint.root_container
    assert root is not None, "the blueprint has no root container"
    empty = []
    for tab, view in walk(root):
        prefixes = DRAWS.get(type(view))
        entities = [e for e in rows if selected(view, e)]
        if not any(shows(rows[e], prefixes, timeline) for e in entities):
            empty.append(f"{tab} / {view.name} ({view.origin}: {len(entities)} entities, none with data on "
                         f"{timeline!r} or static)")
    return empty


def view_count(blueprint: rrb.Blueprint) -> int:
    root = blueprint.root_container
    return 0 if root is None else sum(1 for _ in walk(root))
