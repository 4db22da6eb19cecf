"""PILCO on real rollouts without the platform: :class:`FakeData` plays the orchestrator's trial-data
service (MCAP bytes by index) and :class:`Loop` a minimal orchestrator whose proposals become real rollouts."""

from __future__ import annotations

from schemas.messages import LearnJob, Proposal, RolloutJob, TrialRecord
from schemas.specs import ExperimentSpec, TrialSpec
from workers.learner.strategies import TrialData, get_strategy
from workers.recording import write_trial_mcap
from workers.sim.rollout import run_rollout


class FakeData:
    """Plays the orchestrator's trial-data service: MCAP bytes by index, counting fetches."""

    def __init__(self) -> None:
        self.files: dict[int, bytes] = {}
        self.fetches: list[int] = []

    def fetch(self, index: int) -> bytes:
        self.fetches.append(index)
        return self.files[index]

    @property
    def accessor(self) -> TrialData:
        return TrialData(fetch=self.fetch)


class Loop:
    """A minimal in-memory orchestrator: proposals become real rollouts with MCAP files."""

    def __init__(self, spec: ExperimentSpec, experiment_id: str = "exp-pilco") -> None:
        self.spec, self.experiment_id = spec, experiment_id
        self.trials: list[TrialRecord] = []
        self.data = FakeData()
        self.iteration = 0

    def job(self) -> LearnJob:
        return LearnJob(experiment_id=self.experiment_id, iteration=self.iteration, spec=self.spec,
                        trials=list(self.trials), remaining_trials=self.spec.budget.max_trials - len(self.trials))

    def run(self, trials: list[TrialSpec]) -> None:
        for ts in trials:
            idx = len(self.trials)
            job = RolloutJob(experiment_id=self.experiment_id, trial_index=idx, robot=self.spec.robot,
                             task=self.spec.task, trial=ts)
            traj = run_rollout(job)
            self.data.files[idx] = write_trial_mcap(job, traj)
            self.trials.append(TrialRecord(index=idx, state="done", spec=ts, result=traj.result))
        self.iteration += 1

    def step(self) -> Proposal:
        proposal = get_strategy("pilco").propose(self.job(), self.data.accessor)
        self.run(proposal.trials)
        return proposal
