"""Quality diversity in the contract: the ``map_elites`` and ``ite`` algorithm configs (issue 26, docs/damage.md).

Where it sits: step 1 of the loop (a spec's ``algorithm: {kind: map_elites, ...}`` or ``{kind: ite, ...}``)
and step 5 (the learner's strategies of the same kinds, :mod:`workers.learner.strategies.map_elites` and
:mod:`workers.learner.strategies.ite`, read them). ``map_elites`` builds a behaviour-performance map of gaits
over the behaviour descriptor the robot's card names (the biped's duty factors) and keeps it in its model
artifact; ``model: {save_as: NAME}`` registers it. ``ite`` (Intelligent Trial and Error, Cully et al. 2015)
starts from such a map (``model: {meta: NAME}``) and adapts the experiment's robot, a damaged one, by M-BOA.

What depends on the robot (a card with a behaviour descriptor and the gait policy, a task that scores trials
itself, the grid's size in the descriptor's dimensions, ``ite``'s ``model.meta``) is checked against its card
by :func:`robots.cards.check_spec`. The defaults are those of :mod:`workers.algorithms.qd` (Vassiliades &
Mouret 2018 for the variation, Cully et al. 2015 for M-BOA); a test checks they agree.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, field_validator

from schemas.base import Model
from schemas.magnitudes import MAX_PARAM

#: Most parameters of a searched policy (the archive artifact's bound, ``workers.algorithms.qd.MAX_PARAMS``).
MAX_QD_PARAMS = 64
#: Most trials of one map_elites proposal (the orchestrator's default ``max_proposal_trials``).
MAX_QD_BATCH = 1024


class MapElitesConfig(Model):
    """MAP-Elites (Mouret & Clune 2015) over the gait parameters: a grid archive over the card's behaviour
    descriptor box, one elite per niche, filled by batches of hundreds of trials per learn job.

    Performance of a trial: the walk task's score per second of trial, ``-total_cost / task.duration_s`` (the
    biped: its mean forward speed plus the survival reward of 1 per second when it stays up; a fall loses the
    survival reward of the time left and pays the task's fall penalty). Its descriptor: the trial's result
    (``TrialResult.descriptor``, computed by the worker).
    """

    kind: Literal["map_elites"] = "map_elites"
    policy: Literal["gait"] = Field("gait", description="the searched policy: the biped's gait controller")
    bounds: list[tuple[float, float]] | None = Field(
        None, min_length=1, max_length=MAX_QD_PARAMS,
        description="[low, high] per gait parameter; None: the policy's search box on the robot card")
    cells: int = Field(20, ge=1, le=1000, description="grid cells per descriptor dimension (20 on the biped's two "
                                                       "duty factors: 400 niches); at most 100,000 niches in all")
    batch_size: int = Field(200, ge=1, le=MAX_QD_BATCH, description="trials per learn job (hundreds keep every "
                                                                     "worker busy)")
    initial_trials: int = Field(200, ge=1, le=100_000, description="trials drawn uniformly in the bounds before "
                                                                   "the offspring of elites")
    variation: Literal["iso_line_dd", "gaussian"] = Field(
        "iso_line_dd", description="offspring: iso+line-DD (Vassiliades & Mouret 2018) or Gaussian mutation")
    sigma_iso: float = Field(0.01, ge=0, le=1, description="iso+line-DD's isotropic spread, a fraction of each "
                                                           "parameter's range")
    sigma_line: float = Field(0.2, ge=0, le=10, description="iso+line-DD's spread along the line between parents")
    sigma: float = Field(0.1, ge=0, le=1, description="Gaussian mutation's spread, a fraction of each range")
    qd_offset: float = Field(-10.0, ge=-1e6, le=1e6,
                             description="QD-score offset: a floor below the performance of the trials (the walk "
                                         "task's fall penalty per second of a 1 s trial)")

    @field_validator("bounds")
    @classmethod
    def _bounds(cls, v: list[tuple[float, float]] | None) -> list[tuple[float, float]] | None:
        for i, (lo, hi) in enumerate(v or ()):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"bounds[{i}] = ({lo}, {hi}): expected finite lower < upper")
            if max(abs(lo), abs(hi)) > MAX_PARAM:  # a wider box overflows float64 (schemas.magnitudes)
                raise ValueError(f"bounds[{i}] = ({lo}, {hi}): expected |low|, |high| <= {MAX_PARAM:g}")
        return v


class IteConfig(Model):
    """Intelligent Trial and Error (Cully et al. 2015): M-BOA over the filled niches of the map ``model.meta``
    names, one trial per learn job, each running the chosen niche's gait on the experiment's (damaged) robot.

    The GP lives in the descriptor space scaled to ``[0, 1]`` per dimension by the map's descriptor box (the
    biped's duty factors already are), so ``lengthscale`` is in Cully's units. The experiment stops when the best
    real performance reaches ``alpha`` times the highest posterior mean over the niches, or after ``max_trials``
    trials (or the spec's budget, whichever comes first).
    """

    kind: Literal["ite"] = "ite"
    policy: Literal["gait"] = Field("gait", description="the policy the map's niches hold: the gait controller")
    lengthscale: float = Field(0.4, gt=0, le=100, description="Matern 5/2 length scale, descriptor box units")
    signal_variance: float = Field(1.0, gt=0, le=1e6, description="the kernel's variance (performance^2)")
    noise: float = Field(0.001, gt=0, le=1e6, description="observation noise variance (performance^2)")
    kappa: float = Field(0.05, ge=0, le=100, description="UCB's weight on the posterior standard deviation")
    alpha: float = Field(0.9, gt=0, le=1, description="stop once the best real performance reaches alpha times "
                                                      "the highest posterior mean")
    max_trials: int = Field(20, ge=1, le=10_000, description="most adaptation trials (M-BOA's budget)")
