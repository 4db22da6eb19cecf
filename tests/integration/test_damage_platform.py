"""Damage recovery through the real platform: an orchestrator, a biped worker and a learner as processes.

A tiny ``map_elites`` experiment (two batches of short trials) builds a behaviour map of gaits over the
biped's duty factors, keeps it in its model artifact and registers it as ``walks`` (``gplab models`` lists
it); an ``ite`` experiment on a biped whose left knee has 30 % of its strength starts from ``walks``: it tries
the map's best niche first, then niches of the map chosen by M-BOA, and records the predicted against the real
performance of each trial in its proposals, until it adapts or its budget is spent. Both show in the learner's
Rerun recording (the map's heat map; ITE's prior, posterior, tried niches and trials) and in ``gplab report``'s
figures, the map fetched through the SDK.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from orchestrator.client.sdk import Lab
from orchestrator.telemetry.blueprint import ITE_POSTERIOR, ITE_TRIALS, MAP_ARCHIVE
from orchestrator.telemetry.monitor import recording_files
from robots.cards import spec_from_data
from schemas.specs import GaitPolicySpec
from tests.helpers.procs import ProcGroup, gplab, wait_ready
from tests.helpers.rrd import read_rows
from workers.learner.strategies.map_elites import performance
from workers.model_artifacts import archive_from_bytes
from workers.monitoring.report import build_report, map_artifact
from workers.recording import read_trial_mcap

pytestmark = pytest.mark.integration

DURATION = 0.6
BATCH = 6


def spec(name: str, robot: dict[str, object], algorithm: dict[str, object], model: dict[str, str],
         trials: int) -> object:
    return spec_from_data({"name": name, "robot": {"name": "biped", **robot},
                           "task": {"name": "walk", "duration_s": DURATION}, "algorithm": algorithm,
                           "model": model, "budget": {"max_trials": trials}, "seed": 5})


def test_build_a_tiny_map_then_adapt_a_damaged_biped_from_it(tmp_path: Path, endpoint: str,
                                                             group: ProcGroup) -> None:
    data = tmp_path / "data"
    group.orchestrator(endpoint, data)
    wait_ready(endpoint)
    group.worker(endpoint, "biped1", robot="biped")
    group.learner(endpoint)
    with Lab.connect(endpoint) as lab:
        build = lab.submit(spec("map", {}, {"kind": "map_elites", "cells": 5, "batch_size": BATCH,
                                            "initial_trials": BATCH}, {"save_as": "walks"}, 2 * BATCH + 1))
        final = build.wait(timeout=120, poll_s=0.3)
        assert final.state == "done" and final.trials_done == 2 * BATCH, group.logs()
        trials = build.trials()
        assert all(t.result is not None and t.result.descriptor is not None for t in trials)
        proposals = build.proposals()
        assert [len(p.trials) for p in proposals] == [BATCH, BATCH, 0] and proposals[-1].stop
        assert proposals[1].diagnostics["random_trials"] == 0 and proposals[1].diagnostics["offspring_trials"] == BATCH

        (named,) = lab.models()
        ref = named.ref()
        assert ref is not None and (named.name, named.algorithm, ref.iteration) == ("walks", "map_elites", 2)
        listed = json.loads(gplab("models", "--json", "--connect", endpoint).stdout)
        assert [(m["name"], m["algorithm"]) for m in listed] == [("walks", "map_elites")]
        archive = archive_from_bytes((data / "experiments" / build.id / "models" / "00002.safetensors").read_bytes())
        idx, params, _, perf = archive.elites()
        assert proposals[-1].diagnostics["filled_niches"] == len(idx) >= 2
        # the map holds, per niche, the best of the trials whose worker-computed descriptor falls in it
        cells = archive.cell_of([t.result.descriptor for t in trials if t.result is not None])
        scores = np.array([performance(t.result, DURATION) for t in trials if t.result is not None])
        assert sorted(set(cells.tolist())) == idx.tolist()
        assert all(p == scores[cells == c].max() for c, p in zip(idx, perf, strict=True))

        adapt = lab.submit(spec("adapt", {"strength_knee_left": 0.3}, {"kind": "ite", "max_trials": 4},
                                {"meta": "walks"}, 10))
        done = adapt.wait(timeout=120, poll_s=0.3)
        assert done.state == "done", group.logs()
        tried = adapt.trials()
        assert 1 <= len(tried) <= 4
        rows = [tuple(r) for r in params.tolist()]
        for t in tried:  # each trial ran a niche's gait of the map
            assert isinstance(t.spec.policy, GaitPolicySpec) and tuple(t.spec.policy.params) in rows
        assert tuple(tried[0].spec.policy.params) == rows[int(np.argmax(perf))]  # the map's best niche first
        info = read_trial_mcap(adapt.trial_data(tried[0].index)).info
        assert info is not None and getattr(info.robot, "strength_knee_left", None) == 0.3  # on the damaged robot
        steps = adapt.proposals()
        assert len(steps) == len(tried) + 1 and steps[-1].stop and not steps[-1].trials
        for k, t in enumerate(tried):  # predicted before each trial, its real performance after
            before, after = steps[k].diagnostics, steps[k + 1].diagnostics
            assert after["last_niche"] == before["chosen_niche"]
            assert after["last_predicted_mean"] == pytest.approx(before["predicted_mean"])
            assert t.result is not None and after["last_real"] == pytest.approx(performance(t.result, DURATION))
        assert steps[0].diagnostics["predicted_mean"] == pytest.approx(perf.max())

        # gplab report: the final map through the SDK's model-data, and ITE's trials on the map named by --map
        blob = map_artifact(lab, final, proposals, None)
        assert blob == (data / "experiments" / build.id / "models" / "00002.safetensors").read_bytes()
        rep = build_report(final, trials, proposals, build.trial_data, tmp_path / "map-report", map_bytes=blob)
        assert {"map.png", "map_progress.png"} <= {f.name for f in rep.files}
        ite_rep = build_report(done, tried, steps, adapt.trial_data, tmp_path / "ite-report",
                               map_bytes=map_artifact(lab, done, steps, "walks"))
        assert {"ite_trials.png", "ite_map.png"} <= {f.name for f in ite_rep.files}
        assert [r["niche"] for r in ite_rep.data["ite_trial_records"]] == [s.diagnostics["chosen_niche"]
                                                                           for s in steps[:-1]]

    group.close()  # the learner's recording is complete once it stopped
    rows = read_rows(*recording_files(data, build.id))
    assert f"/{MAP_ARCHIVE}/image" in rows and len(rows[f"/{MAP_ARCHIVE}/image"]) == 2  # the jobs that shipped a map
    rows = read_rows(*recording_files(data, adapt.id))
    assert len(rows[f"/{ITE_POSTERIOR}/tried"][-1].values["Points2D:labels"]) == len(tried)
    assert f"/{ITE_TRIALS}/real" in rows
