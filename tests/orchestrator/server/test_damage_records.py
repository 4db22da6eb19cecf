"""A damaged biped as a robot variant in the engine (real SQLite, no bus): the rollout job carries the damaged
config, and the descriptor a worker reports is stored with the result and served back with the trial."""

from __future__ import annotations

from pathlib import Path

from schemas.messages import Completion, LeaseRequest, Proposal, TrialResult, WorkerDescriptor
from schemas.robots import BipedConfig
from schemas.specs import GaitPolicySpec, TrialSpec
from tests.helpers.engine import LEARN, Clock, open_engine, tx
from tests.helpers.specs import make_spec

BIPED = WorkerDescriptor(worker_id="sim-biped", role="sim", robot="biped")
DAMAGES = [{}, {"strength_knee_left": 0.3}, {"lock_knee_right": 0.2, "shank_length_left": 0.3}]


def test_a_damage_variant_runs_as_its_config_and_its_descriptor_is_kept(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    spec = make_spec(robot={"name": "biped"}, task={"name": "walk", "duration_s": 2.0}, robot_variants=DAMAGES,
                     algorithm={"kind": "random", "policy": "gait", "bounds": [[0.0, 0.5]] * 8, "batch_size": 3},
                     budget={"max_trials": 3})
    exp = tx(e, e.submit, spec)
    lease = tx(e, e.lease, LeaseRequest(worker=LEARN))
    gait = GaitPolicySpec(params=[0.2] * 8)
    tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                 proposal=Proposal(iteration=0, trials=[TrialSpec(policy=gait, seed=k, variant=v)
                                                                        for k, v in enumerate((2, 1, None))])))
    robots = {}
    for _ in range(3):
        rollout = tx(e, e.lease, LeaseRequest(worker=BIPED))
        job = rollout.job
        robots[job.trial_index] = job.robot
        done = TrialResult(total_cost=-1.0 - job.trial_index, success=False, steps=100, interaction_s=2.0,
                           descriptor=[0.1 * job.trial_index, 0.5] if job.trial_index != 2 else None)
        tx(e, e.complete, Completion(lease_id=rollout.lease_id, worker_id=BIPED.worker_id, outcome="done",
                                     result=done))
    assert isinstance(robots[0], BipedConfig) and robots[0].locks() == {"knee_right": 0.2}
    assert robots[0].leg("left") == (0.4, 0.3)
    assert isinstance(robots[1], BipedConfig) and robots[1].strength("knee_left") == 0.3
    assert robots[2] == BipedConfig()
    records = e.queries.trial_records(exp)
    assert [t.variant_overrides for t in records] == [DAMAGES[2], DAMAGES[1], None]
    assert [t.result.descriptor if t.result else "missing" for t in records] == [[0.0, 0.5], [0.1, 0.5], None]
