"""Bayesian optimisation of policy parameters (``algorithm.kind == "bo"``, step 5 of the loop).

A thin mapping from a learn job onto :mod:`workers.algorithms.bo.bayes_opt`:
job -> :class:`~workers.learner.strategies.observations.Observations` -> tensors ->
:func:`~workers.algorithms.bo.bayes_opt.acquire` -> :class:`~schemas.messages.Proposal`.

Iteration 0 (or a job without trials) gets ``initial_trials`` scrambled Sobol points in the box.
Later jobs fit a GP to the negated total costs of the successful trials and optimise
``qLogNoisyExpectedImprovement`` (or ``qUpperConfidenceBound``) for
``q = min(batch_size, parallelism, remaining_trials)`` candidates (one start each; see below for
several), pending trials included as ``X_pending``. With fewer than two distinct observed candidates
the Sobol sequence continues instead.

Falls as an outcome (``survival_constraint``). A trial can end early in a terminal state (the biped's
fall); ``result.steps`` then counts the steps before it. With ``survival_constraint`` the survival
fraction ``steps / round(duration_s / dt)`` (:func:`survival_fractions`; 1 for a trial that ran to the
end) becomes a second GP outcome and qLogNEI is constrained to candidates predicted to survive. So
BO knows which gaits fall and how early, instead of seeing falls only through the cost.

The proposal's predictions: ``incumbent`` (with its ``posterior_mean_cost``), ``candidates``,
``acquisition``, ``posterior_mean_cost`` / ``posterior_std_cost`` (and ``posterior_mean_survival``)
at the candidates and ``slices`` (:func:`~workers.algorithms.bo.bayes_opt.posterior_slices`, which the
monitoring draws; a failure leaves ``{"error": ..., "dims": []}`` instead of failing the job).

Robustness to the start (``starts_per_evaluation = k > 1``). A gait tuned on one perturbed start
often falls from the next: the objective that matters is the expected cost over the start
distribution, and one start is a single noisy sample of it. So every candidate (Sobol or acquired)
runs as ``k`` trials, each with its own trial seed (its own perturbed start), and every finished start
is one observation at the candidate's parameter row; the GP's homoscedastic noise absorbs the spread
between starts, and its posterior mean estimates the expected cost. Design choices:

* Replicates rather than one averaged observation per candidate: for fixed hyperparameters the
  posterior is the same, but the replicates show the marginal likelihood how noisy a start is, a
  candidate with a start still running or lost is still an observation, and nothing has to wait for
  the whole group.
* Not the start perturbation as a GP input (a context): it is 11-dimensional on the biped, and 40
  trials cannot teach a GP 19 dimensions; the start is also not chosen at deployment, so its
  expectation is the objective anyway.
* The budget counts every start (``remaining_trials`` is in trials), so BO compares with random
  search at an equal number of simulated starts; ``initial_trials`` and ``batch_size`` count
  candidates, and a batch holds ``q = min(batch_size, max(1, parallelism // k), ceil(remaining / k))``
  candidates (:func:`~workers.learner.strategies.params.candidate_count`), ``q * k`` trials cut to the
  budget (only the last candidate can get fewer starts).
* With the survival constraint the second GP models the mean survival fraction over starts, so a
  candidate that fell from one of its starts counts as likely to fall.
* The incumbent is the candidate with the lowest mean cost over its starts
  (:func:`~workers.learner.strategies.observations.best_candidate`), never a lucky single start.

* ``replicate: survivors`` (adaptive replication) spends the extra starts where they decide the
  answer: a new candidate runs from one start, so the search sees as many gaits as a one-start BO, and
  each batch first gives up to ``replicate_slots`` trials to the best candidates that have not fallen
  yet and have fewer than ``k`` starts, one more start each
  (:func:`~workers.learner.strategies.observations.survivors_to_confirm`); the acquisition treats
  those re-runs as pending. A gait only becomes the incumbent once it has stood ``k`` starts (or as
  many as any candidate has). Most gaits of a large box fall at once, and a second start of a
  fallen gait teaches the model little: under ``every`` half the budget goes to them.

``k = 1`` is the plain one-start objective above, unchanged.

Determinism without global seeds: every random stream is seeded from ``(spec.seed, iteration)`` with
:func:`~workers.learner.strategies.seeding.stream_seed`; the Sobol design is one sequence per
experiment.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch

from robots.cards import card_for
from schemas.algorithms import BOConfig
from schemas.messages import LearnJob, Proposal, TrialRecord
from schemas.predictions import BOPredictions, BOSlices
from workers.algorithms.bo.bayes_opt import DTYPE, BOSeeds, BOStep, acquire, box_tensor, posterior_slices, sobol_points
from workers.learner.strategies.base import Strategy, TrialData
from workers.learner.strategies.observations import (
    Observations,
    best_candidate,
    collect_observations,
    group_candidates,
    observation_summary,
    survivors_to_confirm,
)
from workers.learner.strategies.params import candidate_count, make_trials, proposed_candidates, repeat_rows
from workers.learner.strategies.seeding import stream_seed


def survival_fractions(trials: Sequence[TrialRecord], indices: Sequence[int], horizon: int) -> list[float]:
    """Fraction of its ``horizon`` control steps each trial in ``indices`` ran before it ended.

    Args:
        trials: The job's trials (each index in ``indices`` must be among them, with a result).
        indices: Trial indices of the observations, in observation order.
        horizon: Control steps of a full trial, ``round(duration_s / dt)``.

    Returns:
        One fraction in ``[0, 1]`` per index: 1 for a trial that ran to the end, less for one a
        terminal state (a fall) ended early.

    Raises:
        ValueError: if ``horizon`` is not positive or an index has no result.
    """
    if horizon < 1:
        raise ValueError(f"a trial needs at least one control step, got horizon {horizon}")
    by_index = {t.index: t for t in trials}
    out = []
    for i in indices:
        r = by_index[i].result if i in by_index else None
        if r is None:
            raise ValueError(f"trial {i} has no result to read its survival from")
        out.append(min(max(r.steps / horizon, 0.0), 1.0))
    return out


def bo_seeds(spec_seed: int, iteration: int) -> BOSeeds:
    """The seeds of every random stream of the acquisition step at ``iteration``."""
    return BOSeeds(
        fit=stream_seed(spec_seed, iteration, "bo.fit"),
        survival_fit=stream_seed(spec_seed, iteration, "bo.fit.survival"),
        mc=stream_seed(spec_seed, iteration, "bo.mc"),
        prune=stream_seed(spec_seed, iteration, "bo.prune"),
        acqf=stream_seed(spec_seed, iteration, "bo.acqf"),
    )


def safe_slices(step: BOStep, box: torch.Tensor, incumbent: torch.Tensor) -> BOSlices:
    """:func:`~workers.algorithms.bo.bayes_opt.posterior_slices`, or an error note when they cannot be computed
    (they are for monitoring only and never fail the learn job)."""
    try:
        return BOSlices.model_validate(posterior_slices(step, box, incumbent))
    except Exception as e:
        return BOSlices(error=f"{type(e).__name__}: {e}", dims=[])


class BOStrategy(Strategy[BOConfig]):
    """Batch Bayesian optimisation with a GP surrogate of the trial cost."""

    config_type = BOConfig

    def propose_for(self, job: LearnJob, config: BOConfig, data: TrialData | None) -> Proposal:
        """Propose the initial Sobol design or the next acquisition-optimal batch.

        Args:
            job: The learn job (budget left).
            config: Its ``spec.algorithm``.
            data: Unused (BO needs only the trial summaries).

        Returns:
            The proposal.
        """
        box = box_tensor(config.bounds)
        k = config.starts_per_evaluation
        survivors = config.replicate == "survivors"
        per = 1 if survivors else k  # starts of a new candidate
        sobol_seed = stream_seed(job.spec.seed, 0, "bo.sobol")  # one sequence per experiment
        skip = proposed_candidates(job.trials)  # Sobol points already used, one per candidate
        obs = collect_observations(job.trials, box.shape[1])
        diagnostics, incumbent = observation_summary(obs, k)
        predictions = BOPredictions(candidates=[])
        if incumbent is not None:
            predictions.incumbent = incumbent
        starts = f" x {per} starts" if per > 1 else ""

        if job.iteration == 0 or not job.trials:
            n = candidate_count(config.initial_trials, per, job.remaining_trials)
            X = sobol_points(box, n, sobol_seed, skip=skip)
            return self._proposal(job, X, per, [], diagnostics, predictions, f"bo: initial Sobol design of {n}{starts}")

        confirm: list[list[float]] = []
        if survivors:
            slots = min(config.batch_size, job.parallelism, job.remaining_trials)
            horizon = job.spec.task.steps(card_for(job.spec.robot).dt)
            confirm = survivors_to_confirm(job.trials, box.shape[1], k, horizon, min(config.replicate_slots, slots))
            q = slots - len(confirm)
        else:
            q = candidate_count(min(config.batch_size, max(1, job.parallelism // k)), k, job.remaining_trials)
        if survivors:
            predictions.confirm = confirm
        again = f" and {len(confirm)} more start(s) of surviving candidates" if confirm else ""
        if q == 0:
            X = torch.empty(0, box.shape[1], dtype=DTYPE)
            return self._proposal(job, X, per, confirm, diagnostics, predictions, f"bo: no new candidate{again}")
        if len(group_candidates(obs)) < 2:
            X = sobol_points(box, q, sobol_seed, skip=skip)
            message = f"bo: {len(obs)} usable observation(s), {q} more Sobol point(s){starts}{again}"
            return self._proposal(job, X, per, confirm, diagnostics, predictions, message)

        best = best_candidate(obs, k)
        assert best is not None  # two candidates observed
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            step = self._acquire(job, config, obs, box, q, best.positions[0], confirm)
        diagnostics.update(step.diagnostics)
        diagnostics["warnings"] = float(len(caught))
        predictions.acquisition = config.acquisition
        predictions.posterior_mean_cost = mean_cost = step.mean_cost.tolist()
        predictions.posterior_std_cost = step.std_cost.tolist()
        if step.mean_survival is not None:
            predictions.posterior_mean_survival = step.mean_survival.tolist()
        assert predictions.incumbent is not None  # two candidates observed
        predictions.incumbent.posterior_mean_cost = step.incumbent_mean_cost
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            predictions.slices = safe_slices(step, box, torch.tensor(best.params, dtype=DTYPE))
        message = (
            f"bo: {q} candidate(s){starts} from {config.acquisition} on {len(obs)} observations{again}"
            + (f" ({obs.excluded} excluded)" if obs.excluded else "")
        )
        proposal = self._proposal(job, step.candidates, per, confirm, diagnostics, predictions, message)
        proposal.expected_cost_before = step.incumbent_mean_cost
        proposal.expected_cost_after = min(mean_cost)
        return proposal

    def _acquire(self, job: LearnJob, config: BOConfig, obs: Observations, box: torch.Tensor, q: int,
                 incumbent: int, confirm: list[list[float]]) -> BOStep:
        """The job's observations as tensors (one row per finished start), handed to
        :func:`~workers.algorithms.bo.bayes_opt.acquire`; ``incumbent`` is a row of the best candidate, and the
        ``confirm`` rows about to run again count as pending."""
        X = torch.tensor(obs.X, dtype=DTYPE)
        Y = -torch.tensor(obs.costs, dtype=DTYPE).unsqueeze(-1)
        survival = None
        if config.survival_constraint:
            horizon = job.spec.task.steps(card_for(job.spec.robot).dt)
            survival = torch.tensor(survival_fractions(job.trials, obs.indices, horizon), dtype=DTYPE).unsqueeze(-1)
        return acquire(
            X, Y, box, q,
            seeds=bo_seeds(job.spec.seed, job.iteration),
            pending=torch.tensor(obs.pending + confirm, dtype=DTYPE) if obs.pending or confirm else None,
            acquisition=config.acquisition,
            ucb_beta=config.ucb_beta,
            num_restarts=config.num_restarts,
            raw_samples=config.raw_samples,
            survival=survival,
            incumbent=incumbent,
        )

    def _proposal(
        self,
        job: LearnJob,
        X: torch.Tensor,
        starts: int,
        confirm: list[list[float]],
        diagnostics: dict[str, float],
        predictions: BOPredictions,
        message: str,
    ) -> Proposal:
        """Wrap ``n x d`` new candidate rows into the proposal for ``job``: first one more start of each
        ``confirm`` row, then ``starts`` trials per new row (each trial with its own seed), cut to the
        budget."""
        rows = X.tolist()
        predictions.candidates = rows
        trial_rows = (confirm + repeat_rows(rows, starts, job.remaining_trials))[: job.remaining_trials]
        return Proposal(
            iteration=job.iteration,
            trials=make_trials(trial_rows, job.spec, job.iteration),
            message=message,
            diagnostics=diagnostics,
            predictions=predictions,
        )
