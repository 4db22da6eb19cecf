"""``gplab report`` on damage recovery: the map_elites heat map and progress, ITE's predicted vs real per trial and
the tried niches on the map, on hand-made experiments (real archive artifacts, hand-made proposals)."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.colors as mcolors
import numpy as np

from schemas.messages import ExperimentStatus, Proposal
from tests.helpers import ite_jobs as ite_t
from tests.helpers import map_elites_jobs as me_t
from workers.model_artifacts import archive_from_bytes, archive_to_bytes
from workers.monitoring.report import build_report
from workers.monitoring.report_damage import damage_report


def status(algorithm: str) -> ExperimentStatus:
    return ExperimentStatus(experiment_id="exp", name="exp", state="done", robot="biped", algorithm=algorithm,
                            trials_done=0, trials_failed=0, trials_running=0, trials_queued=0, max_trials=200,
                            iteration=4, created_at=0.0)


def no_file(index: int) -> bytes:
    raise AssertionError(f"the damage figures read no trial file (asked for {index})")


def test_map_elites_report_draws_the_final_map_and_its_progress(tmp_path: Path) -> None:
    s, store = me_t.spec(), me_t.Store()
    _, proposals = me_t.loop(s, store, 4)
    blob = store.models[("exp", 3)]
    grid = archive_from_bytes(blob).grid()
    rep = build_report(status("map_elites"), [], proposals, no_file, tmp_path, map_bytes=blob)
    assert {p.name for p in rep.files} >= {"map.png", "map_progress.png", "summary.md", "report.json"}
    data = json.loads((tmp_path / "report.json").read_text())
    assert data["map_grid"]["names"] == ["duty_left", "duty_right"]
    values = np.array([[np.nan if v is None else v for v in row] for row in data["map_grid"]["values"]])
    np.testing.assert_array_equal(values, grid)
    filled = [p.diagnostics["filled_niches"] for p in proposals if "filled_niches" in p.diagnostics]
    lines = {ln["label"]: ln for ln in data["map_progress"]}
    assert lines["filled niches"]["y"] == filled and lines["filled niches"]["x"] == [0.0, 1.0, 2.0, 3.0]
    assert lines["QD-score"]["y"] == [p.diagnostics["qd_score"] for p in proposals]
    md = (tmp_path / "summary.md").read_text()
    n = int(np.isfinite(grid).sum())
    assert f"- **behaviour map**: {n} of 25 niches filled (coverage {100 * n / 25:.1f} %)" in md
    assert "![map](map.png)" in md and "![map_progress](map_progress.png)" in md
    assert f"- **map progress** (learn job 3): {filled[-1]:.0f} filled niches" in md
    # the heat map: the grid over the descriptor box, the empty niches masked and drawn light grey
    fig = damage_report("map_elites", "biped", proposals, blob).figures["map"]
    (im,) = fig.axes[0].images
    arr = im.get_array()
    np.testing.assert_array_equal(np.ma.getmaskarray(arr), np.isnan(grid.T))
    np.testing.assert_array_equal(arr.compressed(), grid.T[np.isfinite(grid.T)])
    assert im.get_extent() == [0.0, 1.0, 0.0, 1.0] and im.origin == "lower"
    assert mcolors.to_hex(im.get_cmap().get_bad()) == mcolors.to_hex("lightgrey")
    assert (fig.axes[0].get_xlabel(), fig.axes[0].get_ylabel()) == ("duty_left", "duty_right")


def ite_proposals() -> list[Proposal]:
    """Three adaptation trials as the learn jobs after them reported them, then the stop."""
    tried = [(18, 1.8, 1.0, 0.9), (6, 1.35, 0.4, 0.7), (12, 1.4, 0.2, 1.45)]
    out = [Proposal(iteration=0, trials=[], diagnostics={"trials_observed": 0.0, "chosen_niche": 18.0})]
    for k, (niche, pm, ps, real) in enumerate(tried, start=1):
        d = {"trials_observed": float(k), "last_niche": float(niche), "last_predicted_mean": pm,
             "last_predicted_std": ps, "last_real": real}
        d.update({"best_niche": 12.0} if k == 3 else {"chosen_niche": float(tried[k][0])})
        out.append(Proposal(iteration=k, trials=[], diagnostics=d, stop=k == 3,
                            message="ite: adapted (best real 1.450 >= 0.9 x posterior max 1.500)" if k == 3 else ""))
    return out


def test_ite_report_draws_predicted_vs_real_and_the_tried_niches_on_the_map(tmp_path: Path) -> None:
    archive = ite_t.hand_map()  # niches 18 = cell (3, 3), 6 = (1, 1), 12 = (2, 2) on a 5 x 5 grid over [0, 1]^2
    rep = build_report(status("ite"), [], ite_proposals(), no_file, tmp_path, map_bytes=archive_to_bytes(archive))
    assert {p.name for p in rep.files} >= {"ite_trials.png", "ite_map.png"}
    data = json.loads((tmp_path / "report.json").read_text())
    assert [t["niche"] for t in data["ite_trial_records"]] == [18, 6, 12]
    lines = {ln["label"]: ln for ln in data["ite_trials"]}
    assert lines["real"]["y"] == [0.9, 0.7, 1.45] and lines["real"]["x"] == [1.0, 2.0, 3.0]
    assert lines["predicted mean"]["y"] == [1.8, 1.35, 1.4]
    np.testing.assert_allclose([v for v in lines["predicted ±2σ"]["y"] if v is not None],
                               [-0.2, 3.8, 0.55, 2.15, 1.0, 1.8])
    on_map = {ln["label"]: ln for ln in data["ite_map"]}
    np.testing.assert_allclose(on_map["niches tried, in order"]["x"], [0.7, 0.3, 0.5])
    np.testing.assert_allclose(on_map["niches tried, in order"]["y"], [0.7, 0.3, 0.5])
    np.testing.assert_allclose([on_map["chosen gait"]["x"][0], on_map["chosen gait"]["y"][0]], [0.5, 0.5])
    md = (tmp_path / "summary.md").read_text()
    assert "- **adaptation (ITE)**: 3 trial(s); niches tried in order: 18, 6, 12" in md
    assert "- **best real performance**: 1.45 in niche 12 (trial 3; predicted 1.4 ± 0.4)" in md
    assert "- **chosen gait**: niche 12 (ite: adapted" in md and "![ite_map](ite_map.png)" in md
    # without the map: predicted vs real still, and the summary says how to draw the niches on it
    bare = build_report(status("ite"), [], ite_proposals(), no_file, tmp_path / "bare")
    assert "ite_map.png" not in {p.name for p in bare.files} and "ite_trials.png" in {p.name for p in bare.files}
    assert "pass `--map NAME`" in (tmp_path / "bare" / "summary.md").read_text()


def test_other_algorithms_get_no_damage_figures() -> None:
    rep = damage_report("bo", "biped", ite_proposals(), archive_to_bytes(ite_t.hand_map()))
    assert rep.figures == {} and rep.markdown == [] and rep.data == {}
