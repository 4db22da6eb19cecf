"""Robot variants and named models through the real platform: an orchestrator and a cart-pole worker as
processes on loopback, and a learner in this process that speaks the bus like ``gplab learner`` does.

The learner proposes trials of two pole configurations and ships a model artifact; the orchestrator
refuses a proposal naming a variant the spec lacks (and keeps serving), the worker simulates each
trial's merged robot (its MCAP file says which), and the artifact becomes the named model
``cp-meta``, listed by the SDK and ``gplab models``. A second experiment starting from ``cp-meta`` is
pinned to it, and its learn job's ``base_model`` fetches the bytes through ``TrialData.model``.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from orchestrator.client.bus import Client
from orchestrator.client.sdk import Lab
from robots.cards import spec_from_data
from schemas.endpoints import COMPLETE, LEASE
from schemas.errors import ConflictError, NotFoundError, SpecError
from schemas.messages import Completion, LearnJob, Lease, LeaseRequest, Proposal, WorkerDescriptor
from schemas.specs import RandomPolicySpec, TrialSpec
from tests.helpers.procs import ProcGroup, gplab, wait_ready
from workers.learner.service import model_fetcher, trial_fetcher
from workers.learner.strategies import StrategyError, TrialData
from workers.recording import read_trial_mcap

pytestmark = pytest.mark.integration

LEARNER = WorkerDescriptor(worker_id="learner-in-test", role="learner")
VARIANTS = [{"pole_mass": 0.4, "pole_length": 0.6}, {"pole_mass": 0.8, "pole_length": 0.9}]
MODEL = b"a meta-learned GP, safetensors in real life " * 40


def spec(name: str, **over: object) -> dict[str, object]:
    return {"name": name, "robot": {"name": "cartpole"}, "task": {"name": "balance", "duration_s": 0.5},
            "algorithm": {"kind": "random", "bounds": [[-1, 1]] * 4}, "budget": {"max_trials": 3}, **over}


def learn_lease(client: Client, experiment_id: str) -> Lease:
    reply = client.call(LEASE, LeaseRequest(worker=LEARNER, wait_s=10), timeout=20)
    assert reply.lease is not None and isinstance(reply.lease.job, LearnJob)
    assert reply.lease.job.experiment_id == experiment_id
    return reply.lease


def done(lease: Lease, proposal: Proposal) -> Completion:
    return Completion(lease_id=lease.lease_id, worker_id=LEARNER.worker_id, outcome="done", proposal=proposal)


def test_variants_and_named_models_through_the_platform(tmp_path: Path, endpoint: str, group: ProcGroup) -> None:
    group.orchestrator(endpoint, tmp_path / "data")
    wait_ready(endpoint)
    group.worker(endpoint, "cartpole1")
    train = spec_from_data(spec("cp-train", robot_variants=VARIANTS, model={"save_as": "cp-meta"}))
    with Lab.connect(endpoint) as lab, contextlib.closing(Client.connect(endpoint)) as learner:
        exp = lab.submit(train)
        assert [(m.name, m.experiment_id, m.ref()) for m in lab.models()] == [("cp-meta", exp.id, None)]  # held

        # a proposal naming a variant the spec lacks is refused with the reason; the orchestrator keeps serving
        lease = learn_lease(learner, exp.id)
        trials = [TrialSpec(policy=RandomPolicySpec(), seed=7, variant=v) for v in (0, 1, None)]
        bad = Proposal(iteration=0, trials=[*trials[:2], trials[2].model_copy(update={"variant": 2})],
                       model_b64=base64.b64encode(MODEL).decode())
        with pytest.raises(SpecError, match=r"proposal.trials\[2\].variant: variant 2 is out of range"):
            learner.call(COMPLETE, done(lease, bad))
        assert exp.status().state == "running" and exp.trials() == []
        assert learner.call(COMPLETE, done(lease, bad.model_copy(update={"trials": trials}))).accepted

        final = exp.wait(timeout=60, poll_s=0.5)
        assert final.state == "done" and final.trials_done == 3, group.logs()
        records = exp.trials()
        assert [(t.spec.variant, t.variant_overrides) for t in records] == [(0, VARIANTS[0]), (1, VARIANTS[1]),
                                                                            (None, None)]
        states = []
        for t in records:  # the worker simulated each trial's merged robot, and its trial file says so
            rec = read_trial_mcap(exp.trial_data(t.index))
            assert rec.info is not None and rec.info.robot == train.robot_for(t.spec.variant)
            assert rec.info.trial.variant == t.spec.variant
            states.append(rec.trajectory.states)
        assert not np.allclose(states[0], states[1])  # same seed and actions, another pole: other physics
        lines = gplab("trials", exp.id, "--connect", endpoint).stdout.splitlines()
        assert "variant 0 (pole_mass=0.4,pole_length=0.6)" in lines[0] and "variant 1 (pole_mass=0.8" in lines[1]
        assert "variant" not in lines[2]

        # the artifact of that proposal is the named model, listed by the SDK and the CLI
        (named,) = lab.models()
        ref = named.ref()
        assert ref is not None and (ref.experiment_id, ref.iteration, ref.size) == (exp.id, 0, len(MODEL))
        assert ref.sha256 == hashlib.sha256(MODEL).hexdigest() and (named.robot, named.algorithm) == ("cartpole",
                                                                                                     "random")
        listed = json.loads(gplab("models", "--json", "--connect", endpoint).stdout)
        assert [(m["name"], m["experiment_id"], m["iteration"], m["size"]) for m in listed] == [
            ("cp-meta", exp.id, 0, len(MODEL))]
        table = gplab("models", "--connect", endpoint).stdout.splitlines()
        assert table[0].split() == ["name", "experiment", "iteration", "robot", "algorithm", "size", "updated"]
        assert table[1].split()[:6] == ["cp-meta", exp.id, "0", "cartpole", "random", str(len(MODEL))]
        r = gplab("models", "nope", "--connect", endpoint)
        assert r.returncode == 2 and "no model named 'nope'; known: cp-meta" in r.stderr

        # refusals at submit: the name is held, an unknown meta model; nothing is stored
        with pytest.raises(ConflictError, match=f"'cp-meta' is held by experiment {exp.id}"):
            lab.submit(spec_from_data(spec("cp-again", model={"save_as": "cp-meta"})))
        with pytest.raises(NotFoundError, match="no model named 'cp-mta'; known: cp-meta"):
            lab.submit(spec_from_data(spec("cp-typo", model={"meta": "cp-mta"})))
        assert len(lab.experiments()) == 1

        # an experiment starting from the named model: pinned at submit, its learner fetches the bytes
        unseen = lab.submit(spec_from_data(spec("cp-unseen", robot_variants=[{"pole_mass": 0.7}],
                                                model={"meta": "cp-meta"})))
        lease = learn_lease(learner, unseen.id)
        assert isinstance(lease.job, LearnJob) and lease.job.base_model == ref
        data = TrialData(fetch=trial_fetcher(learner, unseen.id), fetch_model=model_fetcher(learner))
        assert data.model(lease.job.base_model) == MODEL
        with pytest.raises(StrategyError, match="do not have the pinned sha256"):
            data.model(ref.model_copy(update={"sha256": "0" * 64}))
        with pytest.raises(StrategyError, match="bytes arrived"):
            data.model(ref.model_copy(update={"size": len(MODEL) + 1}))
        with pytest.raises(StrategyError, match="no way to fetch"):
            TrialData(fetch=trial_fetcher(learner, unseen.id)).model(ref)
        unseen.cancel()
        assert [m.name for m in lab.models()] == ["cp-meta"]
