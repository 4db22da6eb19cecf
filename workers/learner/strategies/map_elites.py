"""MAP-Elites as a learner strategy (``algorithm.kind == "map_elites"``, step 5 of the loop): the behaviour map.

Mouret & Clune (2015) over the biped's gait parameters, the numerics of :mod:`workers.algorithms.qd`. The
archive is a grid over the behaviour-descriptor box of the robot's card (``card.descriptor``: the biped's
duty factor of each foot), ``cells`` per dimension; its parameter box is ``algorithm.bounds`` or the gait
policy's box on the card. Every learn job:

1. loads the archive the previous learn job shipped (its model artifact, fetched through
   :attr:`TrialData.fetch_model`; :func:`workers.model_artifacts.archive_from_bytes` checks it), which holds
   every trial proposed before that job; without one (the first jobs, or a learner that cannot fetch
   models) it starts an empty archive and inserts every trial so far. The two give the same archive:
   insertion is elitist and in trial order (by proposing iteration, then index);
2. inserts the trials proposed since, each with its descriptor from the trial's result (computed on the
   worker, ``TrialResult.descriptor``) and its performance :func:`performance` (the walk task's score per
   second); trials that failed, carry no descriptor or lie outside the parameter box are counted and left out;
3. proposes ``batch_size`` trials (hundreds, so every worker stays busy): uniform draws in the box until
   ``initial_trials`` were proposed (or while the archive is empty), offspring of the elites after
   (:func:`workers.algorithms.qd.propose`: iso+line-DD or Gaussian mutation);
4. ships the archive as its model artifact (:func:`workers.model_artifacts.archive_to_bytes`), which
   ``model: {save_as: NAME}`` registers as a named model (``gplab models``) for ``ite``.

The orchestrator queues no learn job once the trial budget is spent, so the strategy keeps the last trial of
the budget back: the learn job that sees the last batch ships the final map and stops the experiment.
Diagnostics: filled niches, coverage, QD-score (offset ``qd_offset``), best performance, what this job's
insertions did. Randomness comes only from a generator seeded from ``(spec.seed, iteration)``.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from robots.cards import card_for
from schemas.errors import NotFoundError, SpecError
from schemas.messages import LearnJob, Proposal, TrialRecord, TrialResult
from schemas.qd import MapElitesConfig
from schemas.robots import RobotCard
from workers.algorithms.qd import IMPROVED, NEW, Archive, initial_batch, propose
from workers.learner.strategies.base import Strategy, StrategyError, TrialData
from workers.learner.strategies.observations import is_usable
from workers.learner.strategies.params import make_trials, policy_to_params
from workers.learner.strategies.seeding import stream_seed
from workers.model_artifacts import archive_from_bytes, archive_to_bytes


def performance(result: TrialResult, duration_s: float) -> float:
    """A trial's performance in a behaviour map: the walk task's score per second of trial, ``-total_cost /
    duration_s`` (for the biped: its mean forward speed plus the survival reward of 1 per second when it stays
    up; a fall loses the survival reward of the time left and pays the fall penalty).

    Raises:
        ValueError: ``duration_s`` is not a positive finite number.
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"expected a positive trial duration, got {duration_s}")
    return -float(result.total_cost) / duration_s


def descriptor_box(card: RobotCard) -> tuple[list[float], list[float]]:
    """The behaviour-descriptor box of a robot card, ``(low, high)``.

    Raises:
        StrategyError: the card has no behaviour descriptor.
    """
    if card.descriptor is None:
        raise StrategyError(f"{card.name} reports no behaviour descriptor: a behaviour map needs one")
    return list(card.descriptor.low), list(card.descriptor.high)


def gait_box(card: RobotCard, bounds: Sequence[tuple[float, float]] | None) -> tuple[list[float], list[float]]:
    """The parameter box of the map: ``bounds``, or the gait policy's search box on the card.

    Raises:
        StrategyError: the card has no gait policy, or ``bounds`` has the wrong length.
    """
    gait = card.policy("gait")
    if gait is None:
        raise StrategyError(f"{card.name} has no gait policy: a behaviour map of gaits needs one")
    box = list(bounds) if bounds is not None else list(gait.bounds)
    if len(box) != len(gait.params):
        raise StrategyError(f"expected {len(gait.params)} gait parameter bounds, got {len(box)}")
    return [float(lo) for lo, _ in box], [float(hi) for _, hi in box]


@dataclass
class Evaluated:
    """Rows a map can take: one per finished trial with gait parameters, a descriptor and a finite score.

    Attributes:
        params: ``n`` parameter rows. descriptors: ``n`` descriptor rows. performance: ``n`` scores.
        indices: ``n`` trial indices. excluded: finished trials left out (failed, no descriptor, wrong shape,
            outside the parameter box).
    """

    params: list[list[float]] = field(default_factory=list)
    descriptors: list[list[float]] = field(default_factory=list)
    performance: list[float] = field(default_factory=list)
    indices: list[int] = field(default_factory=list)
    excluded: int = 0


def evaluated(trials: Sequence[TrialRecord], archive: Archive, duration_s: float) -> Evaluated:
    """The rows of ``trials`` the archive can take, in the order given (trials still open are skipped)."""
    out = Evaluated()
    for t in trials:
        if t.state in ("queued", "running") and t.result is None:
            continue
        params = policy_to_params(t.spec.policy)
        r = t.result
        desc = None if r is None else r.descriptor
        ok = (params is not None and r is not None and is_usable(t) and desc is not None
              and len(params) == archive.param_dim and len(desc) == archive.descriptor_dim
              and all(math.isfinite(v) for v in desc))
        if ok:
            x = np.asarray(params)
            ok = bool(((x >= archive.param_lo) & (x <= archive.param_hi)).all())
        if not ok or params is None or r is None or desc is None:
            out.excluded += 1
            continue
        out.params.append(params)
        out.descriptors.append([float(v) for v in desc])
        out.performance.append(performance(r, duration_s))
        out.indices.append(t.index)
    return out


def in_order(trials: Sequence[TrialRecord], since: int) -> list[TrialRecord]:
    """The trials proposed at iteration ``since`` or later, by proposing iteration, then index: insertion order."""
    return sorted((t for t in trials if t.spec.iteration >= since), key=lambda t: (t.spec.iteration, t.index))


def map_diagnostics(archive: Archive, offset: float) -> dict[str, float]:
    """Filled niches, niches, coverage, QD-score and best performance of ``archive``."""
    out = {"filled_niches": float(len(archive)), "niches": float(archive.niches), "coverage": archive.coverage(),
           "qd_score": archive.qd_score(offset)}
    if len(archive):
        out["best_performance"] = float(archive.elites()[3].max())
    return out


class MapElitesStrategy(Strategy[MapElitesConfig]):
    """MAP-Elites over the gait parameters, the archive kept in the learn jobs' model artifacts."""

    config_type = MapElitesConfig

    def propose_for(self, job: LearnJob, config: MapElitesConfig, data: TrialData | None) -> Proposal:
        """Insert the new trials into the archive, propose the next batch and ship the archive.

        Raises:
            StrategyError: the robot has no descriptor or gait policy, or the previous artifact does not fit.
        """
        card = card_for(job.spec.robot)
        lo, hi = descriptor_box(card)
        plo, phi = gait_box(card, config.bounds)
        try:
            fresh = Archive(lo, hi, config.cells, plo, phi)
        except ValueError as e:
            raise StrategyError(f"map_elites: no grid of {config.cells} cells per dimension over {card.name}'s "
                                f"descriptor box: {e}") from None
        archive, since = self._previous(job, fresh, data)
        rows = evaluated(in_order(job.trials, since), archive, job.spec.task.duration_s)
        outcome = np.zeros(0, dtype=np.int8)
        if rows.params:
            outcome = archive.insert(rows.params, rows.descriptors, rows.performance)
        diagnostics = map_diagnostics(archive, config.qd_offset)
        diagnostics.update({"inserted": float(len(rows.params)), "excluded": float(rows.excluded),
                            "new_niches": float(np.sum(outcome == NEW)),
                            "improved_niches": float(np.sum(outcome == IMPROVED)),
                            "evaluations": float(sum(t.result is not None for t in job.trials))})
        blob = archive_to_bytes(archive) if len(archive) else None
        model_b64 = None if blob is None else base64.b64encode(blob).decode()
        if blob is not None:
            diagnostics["model_bytes"] = float(len(blob))
        n = min(config.batch_size, job.remaining_trials - 1)  # the last trial stays back: see the module docstring
        if n <= 0:
            return Proposal(iteration=job.iteration, trials=[], stop=True, diagnostics=diagnostics,
                            model_b64=model_b64, message=f"map_elites: the map is final, {len(archive)} of "
                            f"{archive.niches} niches filled")
        rng = np.random.default_rng(stream_seed(job.spec.seed, job.iteration, "map_elites.variation"))
        n_random = n if not len(archive) else min(n, max(0, config.initial_trials - len(job.trials)))
        parts = []
        if n_random:
            parts.append(initial_batch(archive.param_lo, archive.param_hi, n_random, rng))
        if n - n_random:
            parts.append(propose(archive, n - n_random, rng, config.variation, sigma_iso=config.sigma_iso,
                                 sigma_line=config.sigma_line, sigma=config.sigma))
        batch = np.concatenate(parts).tolist()
        diagnostics.update({"random_trials": float(n_random), "offspring_trials": float(n - n_random)})
        return Proposal(iteration=job.iteration, trials=make_trials(batch, job.spec, job.iteration),
                        diagnostics=diagnostics, model_b64=model_b64,
                        message=f"map_elites: {n_random} random and {n - n_random} offspring trial(s); "
                                f"{len(archive)} of {archive.niches} niches filled")

    @staticmethod
    def _previous(job: LearnJob, fresh: Archive, data: TrialData | None) -> tuple[Archive, int]:
        """The archive of the previous learn job and the first iteration whose trials it lacks, or ``(fresh, 0)``.

        The artifact of iteration ``k`` holds every trial proposed before ``k`` (its job saw them all).
        """
        prev = job.iteration - 1
        if prev < 1 or data is None or data.fetch_model is None:
            return fresh, 0
        try:
            blob = data.fetch_model(job.experiment_id, prev)
        except NotFoundError:  # that job's archive was empty: it shipped none
            return fresh, 0
        try:
            archive = archive_from_bytes(blob)
        except SpecError as e:
            raise StrategyError(f"map_elites: the archive of iteration {prev} does not load: {e}") from None
        same = (archive.cells == fresh.cells and np.array_equal(archive.lo, fresh.lo)
                and np.array_equal(archive.hi, fresh.hi) and np.array_equal(archive.param_lo, fresh.param_lo)
                and np.array_equal(archive.param_hi, fresh.param_hi))
        if not same:
            raise StrategyError(f"map_elites: the archive of iteration {prev} has grid {archive.cells} over another "
                                f"box than this experiment's {fresh.cells}")
        return archive, prev
