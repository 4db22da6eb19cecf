"""Read Rerun recordings back in tests: rows per entity with their timelines and component values."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
from rerun.chunk import RrdReader


@dataclass
class Row:
    """One row of one entity: ``times`` maps timeline to int (sequence, or ns for durations)."""

    static: bool
    times: dict[str, int]
    values: dict[str, Any]


def read_rows(*paths: Path) -> dict[str, list[Row]]:
    """Every row of the recordings in ``paths`` (all files of one experiment merge), by entity path."""
    out: dict[str, list[Row]] = defaultdict(list)
    for path in paths:
        for chunk in RrdReader(path).stream().to_chunks():
            batch = chunk.to_record_batch()
            timelines = set(chunk.timeline_names)
            times = {}
            for name in timelines:
                col = batch.column(name)
                if pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type):
                    col = col.cast(pa.int64())
                times[name] = col.to_pylist()
            comps = {n: batch.column(n).to_pylist() for n in batch.schema.names
                     if n not in timelines and not n.startswith("rerun.controls")}
            for i in range(batch.num_rows):
                out[chunk.entity_path].append(Row(chunk.is_static, {k: v[i] for k, v in times.items()},
                                                  {k: v[i] for k, v in comps.items()}))
    return dict(out)


def scalars(rows: list[Row], timeline: str) -> list[tuple[int, float]]:
    """``(time, value)`` of the temporal single-value ``Scalars`` rows of one entity, sorted by time."""
    pts = [(r.times[timeline], r.values["Scalars:scalars"][0]) for r in rows
           if not r.static and timeline in r.times and r.values.get("Scalars:scalars")]
    return sorted(pts)


def recording_ids(path: Path) -> list[tuple[str, str]]:
    """``(application_id, recording_id)`` of the data recordings in a file."""
    return [(e.application_id, e.recording_id) for e in RrdReader(path).recordings()]
