"""Random search: the baseline strategy (``algorithm.kind == "random"``, step 5 of the loop).

Every learn job, the initial one included, is answered with ``min(batch_size, remaining_trials)``
policy parameter vectors (linear gains, or the biped's gait parameters) drawn uniformly from
``algorithm.bounds``. The draws come from a
``torch.Generator`` seeded from ``(spec.seed, iteration)``, so a job always gets the same answer.
Finished trials are only summarised (best observed cost, incumbent); failed ones are counted and
otherwise ignored.

With ``starts_per_evaluation = k > 1`` every draw runs as ``k`` trials from ``k`` perturbed starts
(the baseline of a robust BO at an equal budget of simulated starts): an iteration draws
``min(batch_size, ceil(remaining / k))`` candidates, and the incumbent is the lowest mean cost over a
candidate's starts. With ``replicate: survivors`` a draw runs from one start and each iteration first
re-runs up to ``replicate_slots`` of the best candidates that have not fallen yet (as BO does).
"""

from __future__ import annotations

import torch

from robots.cards import card_for
from schemas.algorithms import RandomSearchConfig
from schemas.messages import LearnJob, Proposal
from schemas.predictions import SearchPredictions
from workers.learner.strategies.base import Strategy, TrialData
from workers.learner.strategies.observations import collect_observations, observation_summary, survivors_to_confirm
from workers.learner.strategies.params import candidate_count, make_trials, repeat_rows
from workers.learner.strategies.seeding import stream_seed


def uniform_in_box(bounds: list[tuple[float, float]], n: int, seed: int) -> torch.Tensor:
    """Draw ``n`` points uniformly in a box.

    Args:
        bounds: ``d`` pairs ``(low, high)``.
        n: Number of points.
        seed: Seed of the ``torch.Generator`` used for the draws.

    Returns:
        An ``n x d`` float64 tensor with ``low <= x <= high`` row-wise.
    """
    box = torch.tensor(bounds, dtype=torch.float64)  # d x 2
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand(n, box.shape[0], generator=gen, dtype=torch.float64)
    return box[:, 0] + u * (box[:, 1] - box[:, 0])


class RandomSearchStrategy(Strategy[RandomSearchConfig]):
    """Uniform random search over the policy parameters in ``algorithm.bounds``."""

    config_type = RandomSearchConfig

    def propose_for(self, job: LearnJob, config: RandomSearchConfig, data: TrialData | None) -> Proposal:
        """Propose ``min(batch_size, ceil(remaining_trials / starts_per_evaluation))`` uniform draws in the
        bounds, each ``starts_per_evaluation`` times.

        Args:
            job: The learn job (budget left).
            config: Its ``spec.algorithm``.
            data: Unused.

        Returns:
            The proposal, with the incumbent so far and the drawn ``candidates`` in its predictions.
        """
        k = config.starts_per_evaluation
        confirm: list[list[float]] = []
        if config.replicate == "survivors":
            per, slots = 1, min(config.batch_size, job.remaining_trials)
            horizon = job.spec.task.steps(card_for(job.spec.robot).dt)
            confirm = survivors_to_confirm(job.trials, len(config.bounds), k, horizon,
                                           min(config.replicate_slots, slots))
            n = slots - len(confirm)
        else:
            per = k
            n = candidate_count(config.batch_size, k, job.remaining_trials)
        X = uniform_in_box(config.bounds, n, stream_seed(job.spec.seed, job.iteration, "random.uniform"))
        rows = X.tolist()
        obs = collect_observations(job.trials, len(config.bounds))
        diagnostics, incumbent = observation_summary(obs, k)
        predictions = SearchPredictions(candidates=rows)
        if incumbent is not None:
            predictions.incumbent = incumbent
        if config.replicate == "survivors":
            predictions.confirm = confirm
        starts = f" x {per} starts" if per > 1 else ""
        again = f" and {len(confirm)} more start(s) of surviving candidates" if confirm else ""
        trial_rows = (confirm + repeat_rows(rows, per, job.remaining_trials))[: job.remaining_trials]
        return Proposal(
            iteration=job.iteration,
            trials=make_trials(trial_rows, job.spec, job.iteration),
            message=f"random: {n} uniform draws{starts}{again} ({len(obs)} observations so far)",
            expected_cost_before=diagnostics.get("best_observed_cost"),
            diagnostics=diagnostics,
            predictions=predictions,
        )
