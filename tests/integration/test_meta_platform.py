"""Meta-RL through the real platform: an orchestrator, two cart-pole workers and a learner as processes.

A training experiment over two pole configurations trains the latent-variable GP and registers it as
``cp-meta``; an experiment on a configuration it never saw starts from that name: no random trial, the
shared GP unchanged, the first trial planned from the latent prior and the belief refined on the worker
during the trial. The experiment's Rerun recording holds the latent embeddings and ``gplab report`` draws
them.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from orchestrator.client.sdk import Lab
from orchestrator.telemetry.blueprint import LATENTS, SIM_TIME, default_blueprint
from orchestrator.telemetry.monitor import recording_files
from robots.cards import spec_from_data
from schemas.gpmpc import GPMPCPolicySpec
from schemas.specs import RandomPolicySpec
from tests.helpers.blueprint_check import empty_views
from tests.helpers.procs import ProcGroup, gplab, wait_ready
from tests.helpers.rrd import read_rows
from workers.model_artifacts import model_from_bytes
from workers.recording import read_trial_mcap

pytestmark = pytest.mark.integration

STEPS = 10
ALGORITHM = {"kind": "gpmpc_meta", "horizon": 5, "inducing_points": 20, "train_iters": 40, "mc_samples": 2,
             "guide_iters": 3, "guide_restarts": 1, "latent_update_every": 4}


def spec(name: str, variants: list[dict[str, float]], model: dict[str, str], trials: int) -> object:
    return spec_from_data({
        "name": name, "robot": {"name": "cartpole", "max_force": 20.0, "noise_std": 0.01},
        "robot_variants": variants, "task": {"name": "swingup", "duration_s": STEPS * 0.1},
        "algorithm": ALGORITHM, "model": model, "budget": {"max_trials": trials}, "seed": 3})


def test_train_a_meta_model_then_start_an_unseen_configuration_from_it(tmp_path: Path, endpoint: str,
                                                                         group: ProcGroup) -> None:
    data = tmp_path / "data"
    group.orchestrator(endpoint, data)
    wait_ready(endpoint)
    group.worker(endpoint, "cartpole1")
    group.worker(endpoint, "cartpole2")
    group.learner(endpoint)
    variants = [{"pole_mass": 0.4, "pole_length": 0.6}, {"pole_mass": 0.8, "pole_length": 0.6}]
    with Lab.connect(endpoint) as lab:
        train = lab.submit(spec("meta-train", variants, {"save_as": "cp-meta"}, 4))
        final = train.wait(timeout=240, poll_s=0.5)
        assert final.state == "done", group.logs()
        trials = train.trials()
        assert [(type(t.spec.policy), t.spec.variant) for t in trials] == [
            (RandomPolicySpec, 0), (RandomPolicySpec, 1), (GPMPCPolicySpec, 0), (GPMPCPolicySpec, 1)]
        assert all(t.result is not None and t.result.failure_reason is None for t in trials), trials
        (named,) = lab.models()
        ref = named.ref()
        assert ref is not None and ref.experiment_id == train.id and named.algorithm == "gpmpc_meta"
        trained = model_from_bytes((data / "experiments" / train.id / "models" /
                                    f"{ref.iteration:05d}.safetensors").read_bytes())
        assert trained.latent is not None and trained.latent.train_mean is not None
        assert trained.latent.train_mean.shape == (2, 2)

        unseen = lab.submit(spec("meta-unseen", [{"pole_mass": 0.6, "pole_length": 0.7}], {"meta": "cp-meta"}, 2))
        done = unseen.wait(timeout=240, poll_s=0.5)
        assert done.state == "done", group.logs()
        first, second = unseen.trials()
        pol = first.spec.policy
        assert isinstance(pol, GPMPCPolicySpec) and pol.latent is not None  # no random trial: planned at once
        assert trained.latent.train_var is not None  # from the training configurations' population of latents
        torch.testing.assert_close(torch.tensor(pol.latent.mean, dtype=torch.float64),
                                   trained.latent.train_mean.mean(dim=0))
        shipped = model_from_bytes((data / "experiments" / unseen.id / "models" /
                                    f"{pol.model.iteration:05d}.safetensors").read_bytes())
        assert torch.equal(shipped.dynamics.support, trained.dynamics.support)  # the shared GP was not retrained
        info = read_trial_mcap(unseen.trial_data(first.index)).trajectory.step_info or []
        assert len(info) == STEPS and info[-1]["latent_std_0"] < pol.latent.var[0] ** 0.5  # refined online
        assert isinstance(second.spec.policy, GPMPCPolicySpec) and second.spec.policy.latent is not None
        assert all(v1 < v0 for v1, v0 in zip(second.spec.policy.latent.var, pol.latent.var, strict=True))

    out = tmp_path / "report"
    r = gplab("report", train.id, "--out", str(out), "--connect", endpoint)
    assert r.returncode == 0, r.stderr
    assert (out / "latents.png").is_file()
    summary = (out / "summary.md").read_text()
    assert "| pole_length=0.6,pole_mass=0.4 | 2 |" in summary
    assert json.loads((out / "report.json").read_text())["latent_labels"] == [
        "pole_length=0.6,pole_mass=0.4", "pole_length=0.6,pole_mass=0.8"]
    # with every process stopped (its recording finished), no view of the default layout opens empty
    group.close()
    rows = read_rows(*recording_files(data, train.id))
    assert f"/{LATENTS}/0/mean" in rows and f"/{LATENTS}/1/ellipse" in rows
    train_spec = spec("meta-train", variants, {"save_as": "cp-meta"}, 4)
    assert empty_views(default_blueprint(train_spec), rows, SIM_TIME) == []
