"""Damage recovery in the recording, read back with ``rerun.chunk.RrdReader`` (real recordings, no viewer): the
map_elites archive as a heat map with its progress, ITE's prior, posterior, tried niches and trials, and the tab."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from orchestrator.telemetry.blueprint import (
    ITE_GAIT,
    ITE_POSTERIOR,
    ITE_PRIOR,
    ITE_TRIALS,
    MAP_ARCHIVE,
    MAP_COVERAGE,
    MAP_QD,
    SIM_TIME,
    default_blueprint,
    tab_blueprints,
)
from orchestrator.telemetry.damage import EMPTY, VIRIDIS, colors, heat_map, niche_cell
from orchestrator.telemetry.monitor import Monitor, recording_files
from schemas.messages import Proposal, TrialRecord
from tests.helpers import ite_jobs as ite_t
from tests.helpers import map_elites_jobs as me_t
from tests.helpers.blueprint_check import empty_views
from tests.helpers.rrd import Row, read_rows
from workers.algorithms import qd
from workers.learner.damage_view import DamageViews, ite_picture
from workers.learner.strategies import get_strategy
from workers.model_artifacts import archive_from_bytes


def latest(rows: dict[str, list[Row]], path: str) -> dict:
    """The values of the newest row of ``/path`` (by trial, then as logged)."""
    return sorted(rows[f"/{path}"], key=lambda r: r.times.get("trial", -1))[-1].values


def pixels(values: dict) -> np.ndarray:
    fmt = values["Image:format"][0]
    return np.asarray(values["Image:buffer"][0], dtype=np.uint8).reshape(fmt["height"], fmt["width"], 3)


def test_heat_map_projection_and_colours() -> None:
    g = np.full((3, 2, 2), np.nan)
    g[0, 1, 0], g[0, 1, 1], g[2, 0, 1] = 1.0, 3.0, -1.0
    hm = heat_map(g, [0, 0, 0], [1, 2, 3], ["a", "b", "c"])
    assert hm.names == ("a", "b") and hm.hi == (1.0, 2.0)
    assert hm.values[0, 1] == 3.0 and hm.values[2, 0] == -1.0 and np.isnan(hm.values[1]).all()
    one = heat_map(np.array([0.5, np.nan]), [0], [1], ["a"])
    assert one.values.shape == (2, 1) and one.names == ("a", "-")
    rgb = colors(np.array([0.0, 1.0, 0.5, np.nan]), (0.0, 1.0))
    assert rgb[0].tolist() == VIRIDIS[0].tolist() and rgb[1].tolist() == VIRIDIS[-1].tolist()
    assert rgb[2].tolist() == VIRIDIS[2].tolist() and tuple(rgb[3]) == EMPTY
    assert niche_cell(7, (3, 4)) == (1, 3) and niche_cell(2, (5,)) == (2, 0)
    with pytest.raises(ValueError, match="d bounds and names"):
        heat_map(g, [0, 0], [1, 1], ["a", "b"])


def test_map_elites_draws_its_archive_and_progress(tmp_path: Path) -> None:
    s, store = me_t.spec(), me_t.Store()
    trials, proposals = me_t.loop(s, store, 4)
    m, views = Monitor("learner", tmp_path), DamageViews()
    for it, p in enumerate(proposals):
        views.log(m, me_t.job(s, [t for t in trials if t.spec.iteration < it], it), p, store.data())
    m.close()
    rows = read_rows(*recording_files(tmp_path, "exp"))
    final = archive_from_bytes(store.models[("exp", 3)])
    img = pixels(latest(rows, f"{MAP_ARCHIVE}/image"))
    assert img.shape == (5, 5, 3)
    grid = final.grid()  # (duty_left, duty_right): column i, row 4 - j
    perf = grid[np.isfinite(grid)]
    for i in range(5):
        for j in range(5):
            px = tuple(img[4 - j, i])
            if np.isnan(grid[i, j]):
                assert px == EMPTY
            else:
                assert px != EMPTY
                assert px == tuple(colors(np.array([grid[i, j]]), (perf.min(), perf.max()))[0])
    best = np.unravel_index(np.nanargmax(grid), grid.shape)
    assert tuple(img[4 - best[1], best[0]]) == tuple(VIRIDIS[-1].astype(np.uint8))
    labels = latest(rows, f"{MAP_ARCHIVE}/ticks")["Points2D:labels"]
    assert "duty_left" in labels and "↑ duty_right" in labels
    legend = latest(rows, f"{MAP_ARCHIVE}/legend")["Points2D:labels"]
    assert legend[-1].endswith(f"grey: empty ({25 - len(final)} of 25)")
    # the picture is on the trial timeline and at sim_time 0, one per learn job that shipped an archive
    assert sorted(r.times["trial"] for r in rows[f"/{MAP_ARCHIVE}/image"]) == [20, 40, 60]
    assert all(r.times[SIM_TIME] == 0 for r in rows[f"/{MAP_ARCHIVE}/image"])
    # coverage and QD-score against evaluations: one point per learn job, in the order of the evaluations
    for path, key in ((MAP_COVERAGE, "coverage"), (MAP_QD, "qd_score")):
        pts = np.asarray(latest(rows, f"{path}/points")["Points2D:positions"])
        assert len(pts) == 3 and np.all(np.diff(pts[:, 0]) > 0)
        values = [p.diagnostics[key] for p in proposals[1:]]
        # scene y points down: a larger value is drawn higher (smaller y)
        assert np.array_equal(np.argsort(-pts[:, 1], kind="stable"), np.argsort(values, kind="stable"))
        assert "evaluations" in latest(rows, f"{path}/ticks")["Points2D:labels"]
    bp = default_blueprint(s, active_tab=2)
    assert [n for n, _ in tab_blueprints(s)] == ["steps", "trials", "map_elites"]
    assert [e for e in empty_views(bp, rows, SIM_TIME) if "MAP-Elites" in e] == []


def test_ite_draws_prior_posterior_tried_niches_and_trials(tmp_path: Path) -> None:
    archive = ite_t.hand_map()
    s, ref, data = ite_t.setup(archive, lengthscale=0.15)
    strategy = get_strategy("ite")
    m, views = Monitor("learner", tmp_path), DamageViews()
    trials: list[TrialRecord] = []
    proposals: list[Proposal] = []
    reals = [0.9, 0.7, 1.7]
    for k in range(4):
        j = ite_t.job(s, ref, list(trials))
        p = strategy.propose(j, data)
        views.log(m, j, p, data)
        proposals.append(p)
        if p.stop or k == 3:
            break
        trials.append(ite_t.ran(p, len(trials), reals[k]))
    m.close()
    idx, _, desc, perf = archive.elites()
    tried = [int(p.diagnostics["chosen_niche"]) for p in proposals if "chosen_niche" in p.diagnostics]
    assert len(tried) >= 2
    # M-BOA by hand over the same trials: the posterior mean the picture holds
    reference = qd.MBOA(desc, perf, lengthscale=0.15)
    for niche, real in zip(tried, reals, strict=False):
        reference.observe(int(np.flatnonzero(idx == niche)[0]), real)
    last_job = ite_t.job(s, ref, list(trials))
    pic = ite_picture(last_job, proposals[-1], archive, s.algorithm)  # type: ignore[arg-type]
    mean, _ = reference.posterior()
    for row, niche in enumerate(idx):
        assert pic.posterior.values[niche_cell(int(niche), archive.cells)] == pytest.approx(mean[row], rel=1e-9)
        assert pic.prior.values[niche_cell(int(niche), archive.cells)] == perf[row]
    assert np.isnan(pic.posterior.values).sum() == 25 - len(idx)
    assert pic.tried == [niche_cell(n, archive.cells) for n in tried[: len(trials)]]
    assert pic.real == reals[: len(trials)] and pic.predicted[0] == 1.8
    assert pic.threshold == pytest.approx(0.9 * mean.max())

    rows = read_rows(*recording_files(tmp_path, "adapt-exp"))
    for base in (ITE_PRIOR, ITE_POSTERIOR):
        v = latest(rows, f"{base}/tried")
        assert v["Points2D:labels"] == [str(k + 1) for k in range(len(trials))]
        centres = [[c[0] + 0.5, 5 - c[1] - 0.5] for c in pic.tried]
        np.testing.assert_allclose(v["Points2D:positions"], centres)
        assert latest(rows, f"{base}/chosen")["Points2D:labels"] == ["chosen gait"]
        assert "duty_left" in latest(rows, f"{base}/ticks")["Points2D:labels"]
    prior_img = pixels(latest(rows, f"{ITE_PRIOR}/image"))
    post_img = pixels(latest(rows, f"{ITE_POSTERIOR}/image"))
    (bi, bj) = niche_cell(archive.best(), archive.cells)
    assert tuple(prior_img[4 - bj, bi]) != tuple(post_img[4 - bj, bi])  # the damage lowered the map's best gait
    empties = [(i, j) for i in range(5) for j in range(5) if np.isnan(pic.prior.values[i, j])]
    assert all(tuple(post_img[4 - j, i]) == EMPTY for i, j in empties)
    # predicted (±2σ) against real per trial; the stop line at alpha times the posterior max
    assert latest(rows, f"{ITE_TRIALS}/real")["Points2D:labels"] == [f"{r:.3g}" for r in reals[: len(trials)]]
    assert len(latest(rows, f"{ITE_TRIALS}/band")["LineStrips2D:strips"]) == len(trials)
    assert latest(rows, f"{ITE_TRIALS}/stop")["LineStrips2D:labels"] == [f"stop at {pic.threshold:.3g}"]
    gait = latest(rows, ITE_GAIT)["TextDocument:text"][0]
    last = proposals[-1].diagnostics
    shown = int(last.get("chosen_niche", last.get("best_niche", -1)))
    assert f"niche {shown}" in gait and "duty_left" in gait and "gait parameters" in gait
    bp = default_blueprint(s, active_tab=2)
    assert [n for n, _ in tab_blueprints(s)] == ["steps", "trials", "ite"]
    assert [e for e in empty_views(bp, rows, SIM_TIME) if "ITE" in e] == []


def test_a_picture_that_cannot_be_made_never_raises(tmp_path: Path) -> None:
    s, _, data = ite_t.setup()
    bad = ite_t.setup(blob=b"not a map")[1]
    m = Monitor("learner", tmp_path)
    j = ite_t.job(s, bad, [])
    DamageViews().log(m, j, Proposal(iteration=0, trials=[]), data)  # the bytes are not a map: a warning
    me = me_t.spec()
    DamageViews().log(m, me_t.job(me, [], 1), Proposal(iteration=1, trials=[], model_b64="AAAA"), None)
    m.close()
    assert not any(k.startswith(("/ite", "/map")) for p in recording_files(tmp_path, "adapt-exp")
                   for k in read_rows(p))
