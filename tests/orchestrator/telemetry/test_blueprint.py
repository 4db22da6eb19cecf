"""The default layout: tabs per algorithm, colours per trial, and the empty-view check on synthetic rows.

The check against real recordings runs in the platform tests (``tests/integration``); here it is shown to
flag what the viewer would open empty.
"""

from __future__ import annotations

import pytest
import rerun.blueprint as rrb

from orchestrator.telemetry.blueprint import (
    ACTUAL,
    LOWER,
    MEAN,
    SIM_TIME,
    default_blueprint,
    tab_blueprints,
    trial_color,
)
from tests.helpers.blueprint_check import empty_views, view_count, walk
from tests.helpers.rrd import Row
from tests.helpers.specs import make_spec


def test_tabs_per_algorithm() -> None:
    bo = make_spec(algorithm={"kind": "bo", "bounds": [[0, 1]] * 4})
    assert [n for n, _ in tab_blueprints(bo)] == ["steps", "trials", "bo"]
    names = {v.name for _, v in walk(default_blueprint(bo).root_container)}  # type: ignore[arg-type]
    assert {"p0: posterior cost ±2σ, acquisition", "p3: posterior cost ±2σ, acquisition"} <= names
    assert [n for n, _ in tab_blueprints(make_spec())] == ["steps", "trials"]
    with pytest.raises(ValueError, match="has 2 tabs"):
        default_blueprint(make_spec(), active_tab=2)


def test_one_colour_per_trial_lighter_for_the_prediction() -> None:
    assert trial_color(0) != trial_color(1)
    real, mean, band = trial_color(4, ACTUAL), trial_color(4, MEAN), trial_color(4, LOWER)
    assert all(r <= m <= b for r, m, b in zip(real, mean, band, strict=True)) and real != band
    assert len({trial_color(i) for i in range(12)}) == 12 and trial_color(4) == trial_color(4 + 12)  # cycles


def test_the_check_flags_views_that_open_empty() -> None:
    """A series only on the ``trial`` timeline, or text only on ``log_time``, is empty on ``sim_time``."""
    bp = rrb.Blueprint(rrb.Horizontal(
        rrb.TimeSeriesView(origin="/trials", contents=["/trials/cost"], name="per trial"),
        rrb.TextLogView(origin="/events", name="events"),
        rrb.BarChartView(origin="/trials/bars", name="bars"),
        rrb.TimeSeriesView(origin="/state/x", name="x")))
    rows = {
        "/trials/cost": [Row(False, {"trial": 0}, {"Scalars:scalars": [1.0]})],
        "/events": [Row(False, {"log_time": 5}, {"TextLog:text": ["hi"]})],
        "/trials/bars/real_cost": [Row(True, {}, {"BarChart:values": [{"buffer": [1.0]}]})],
        "/state/x/trial_0000_actual": [Row(False, {"trial": 0, "sim_time": 0}, {"Scalars:scalars": [0.1]})],
    }
    assert view_count(bp) == 4
    empty = empty_views(bp, rows, SIM_TIME)
    assert [e.split(" (")[0] for e in empty] == [" / per trial", " / events"]
    assert [e.split(" (")[0] for e in empty_views(bp, rows, "log_time")] == [" / per trial", " / x"]
