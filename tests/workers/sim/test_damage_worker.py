"""The sim worker's rollout handler on a damaged biped: its completion carries the descriptor it computed, and the
trial file it sends records the damaged config and the same result."""

from __future__ import annotations

import base64

from robots.biped.gait import REFERENCE_GAIT
from schemas.messages import Lease, RolloutJob
from schemas.robots import BipedConfig
from workers.recording import read_trial_mcap
from workers.runtime import JobContext
from workers.sim.service import rollout_handler


def test_the_worker_reports_the_descriptor_of_a_damaged_biped_trial() -> None:
    job = RolloutJob.model_validate(dict(
        experiment_id="dmg", trial_index=4, robot=BipedConfig(strength_knee_left=0.3, extra_torso_mass=2.0),
        task=dict(name="walk", duration_s=2.0),
        trial=dict(policy=dict(kind="gait", params=list(REFERENCE_GAIT)), seed=7, variant=1)))
    lease = Lease(lease_id="l-1", job_id=1, attempt=1, ttl_s=5.0, job=job)
    done = rollout_handler("w-1")(lease, JobContext(lease))
    assert done.outcome == "done" and done.result is not None and done.mcap_b64 is not None
    d = done.result.descriptor
    assert d is not None and len(d) == 2 and all(0.0 <= v <= 1.0 for v in d) and max(d) > 0.0
    recorded = read_trial_mcap(base64.b64decode(done.mcap_b64))
    assert recorded.info is not None and recorded.info.robot == job.robot
    assert recorded.result == done.result
