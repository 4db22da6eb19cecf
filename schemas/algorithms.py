"""Algorithm configs: what a spec's ``algorithm`` holds, a union discriminated on ``kind``.

``random`` (:class:`RandomSearchConfig`, the baseline), ``bo`` (:class:`BOConfig`), ``pilco``
(:class:`PilcoConfig`), GP-MPC's ``gpmpc`` and ``gpmpc_meta`` (:mod:`schemas.gpmpc`), and quality
diversity's ``map_elites`` and ``ite`` (:mod:`schemas.qd`). Each field
says its bounds and what it does; the learner's strategy of the same ``kind`` reads it
(``workers/learner/strategies/``). :class:`schemas.specs.ExperimentSpec` holds one as ``algorithm``.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from annotated_types import MaxLen
from pydantic import Field, field_validator, model_validator

from schemas.base import MAX_DIM, Model
from schemas.gpmpc import GPMPCConfig, MetaGPMPCConfig
from schemas.magnitudes import MAX_PARAM
from schemas.qd import IteConfig, MapElitesConfig

Bounds = Annotated[list[tuple[float, float]], MaxLen(MAX_DIM)]
#: Upper bound of ``starts_per_evaluation`` (random search and BO).
MAX_STARTS_PER_EVALUATION = 16
REPLICATE_DOC = ("'every': each candidate runs from starts_per_evaluation starts; 'survivors': a new candidate "
                 "runs from one start, and each batch first gives up to replicate_slots of its trials to the "
                 "best candidates (lowest mean cost) that ran every start to the end without falling and have "
                 "fewer than starts_per_evaluation starts: one more start each")
STARTS_DOC = ("perturbed starts each candidate runs from: one trial per start, each with its own seed (the "
              "start and noise of a trial); the budget (max_trials) counts every start, so an experiment "
              "evaluates about max_trials / starts_per_evaluation candidates")


def _check_bounds(bounds: Bounds) -> Bounds:
    """Each ``[low, high]`` finite, ``low < high``, both within ``+-MAX_PARAM`` (1e6, :mod:`schemas.magnitudes`):
    a wider box has draws (and a width) that overflow float64 in the learner."""
    for i, (lo, hi) in enumerate(bounds):
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"bounds[{i}] = ({lo}, {hi}): expected finite lower < upper")
        if max(abs(lo), abs(hi)) > MAX_PARAM:
            raise ValueError(f"bounds[{i}] = ({lo}, {hi}): expected |low|, |high| <= {MAX_PARAM:g}")
    return bounds


class RandomSearchConfig(Model):
    """Baseline: linear-feedback gains drawn uniformly from a box, ``batch_size`` per iteration."""

    kind: Literal["random"] = "random"
    policy: Literal["linear", "gait"] = "linear"
    bounds: Bounds = Field(min_length=1, description="[low, high] per policy parameter (row-major W, or the gait's 8)")
    batch_size: int = Field(4, ge=1, le=256, description="candidates per iteration")
    starts_per_evaluation: int = Field(1, ge=1, le=MAX_STARTS_PER_EVALUATION, description=STARTS_DOC)
    replicate: Literal["every", "survivors"] = Field("every", description=REPLICATE_DOC)
    replicate_slots: int = Field(1, ge=1, le=64, description="with replicate 'survivors': trials of a batch that "
                                                           "may re-run survivors")

    _b = field_validator("bounds")(_check_bounds)


class BOConfig(Model):
    """Bayesian optimisation of policy parameters (linear gains or the biped's gait): BoTorch SingleTaskGP +
    an acquisition.

    ``starts_per_evaluation > 1`` makes robustness to the start part of the objective: each candidate
    runs from that many perturbed starts, every start is one observation at the candidate's parameters,
    and the GP's noise absorbs the start-to-start spread, so the model's mean is the expected cost over
    the start distribution (see :mod:`workers.learner.strategies.bo`). ``initial_trials`` and
    ``batch_size`` count candidates; the budget counts starts. ``replicate: survivors`` spends the extra
    starts only on the candidates that look best and have not fallen yet (adaptive replication).
    """

    kind: Literal["bo"] = "bo"
    policy: Literal["linear", "gait"] = "linear"
    bounds: Bounds = Field(min_length=1, description="[low, high] per policy parameter (row-major W, or the gait's 8)")
    initial_trials: int = Field(4, ge=1, le=256, description="Sobol candidates before the first GP fit")
    batch_size: int = Field(2, ge=1, le=64, description="candidates per batch, upper bound; capped by live workers "
                                                       "divided by starts_per_evaluation")
    acquisition: Literal["qlognei", "ucb"] = "qlognei"
    ucb_beta: float = Field(2.0, gt=0)
    num_restarts: int = Field(8, ge=1, le=128)
    raw_samples: int = Field(256, ge=8, le=8192)
    survival_constraint: bool = Field(
        False,
        description="model the fraction of each trial survived before a terminal state (the biped's fall) "
                    "with a second GP and require a full trial (constrained qLogNEI)",
    )
    starts_per_evaluation: int = Field(1, ge=1, le=MAX_STARTS_PER_EVALUATION, description=STARTS_DOC)
    replicate: Literal["every", "survivors"] = Field("every", description=REPLICATE_DOC)
    replicate_slots: int = Field(1, ge=1, le=64, description="with replicate 'survivors': trials of a batch that "
                                                           "may re-run survivors")

    _b = field_validator("bounds")(_check_bounds)

    @model_validator(mode="after")
    def _constraint_needs_nei(self) -> BOConfig:
        if self.survival_constraint and self.acquisition != "qlognei":
            raise ValueError("survival_constraint needs acquisition 'qlognei' (UCB takes no outcome constraint)")
        return self


class PilcoConfig(Model):
    """PILCO (Deisenroth & Rasmussen 2011): GP dynamics + moment matching + policy search."""

    kind: Literal["pilco"] = "pilco"
    policy: Literal["rbf", "linear"] = "rbf"
    n_basis: int = Field(50, ge=1, le=500, description="RBF centres")
    horizon_s: float | None = Field(None, gt=0, le=600, description="prediction horizon; default: the trial length")
    initial_random_trials: int = Field(1, ge=1, le=100)
    optimiser_iters: int = Field(100, ge=1, le=5000, description="L-BFGS iterations per restart")
    optimiser_rel_tol: float = Field(1e-4, ge=0, le=0.1,
                                     description="a restart ends when 10 evaluations improve its best J by less than "
                                     "this fraction (0: run every iteration)")
    restarts: int = Field(1, ge=1, le=20)
    fresh_starts: int = Field(0, ge=0, le=32,
                              description="fresh initial policies screened beside the warm start every learn "
                              "iteration (one batched L-BFGS of screen_iters iterations); the best predicted J "
                              "is continued (0: no screen)")
    screen_iters: int = Field(10, ge=1, le=1000, description="L-BFGS iterations of the batched screen")
    stall_trials: int = Field(0, ge=0, le=100,
                              description="re-initialise when the last this many learned trials all failed, none "
                              "of them lowered the best real cost of the learned trials before them by "
                              "stall_rel_tol, and the optimisation lowered the warm start's predicted J by less "
                              "than stall_rel_tol: optimise again from the fresh starts alone (needs fresh_starts; "
                              "0: never)")
    stall_rel_tol: float = Field(0.05, ge=0, le=1, description="the relative improvement that is not a stall")
    gp_iters: int = Field(150, ge=1, le=5000)
    gp_restarts: int = Field(2, ge=1, le=20)
    gp_optimizer: Literal["adam", "lbfgs"] = Field(
        "adam", description="the GP hyperparameter fit: Adam (lr 0.05, gp_iters steps) or L-BFGS (strong Wolfe, "
        "at most gp_iters iterations)")
    sparse_threshold: int = Field(300, ge=10, le=100_000, description="training points before the sparse GP")
    inducing_iters: int = Field(100, ge=0, le=5000,
                                description="past sparse_threshold: L-BFGS iterations that move the FITC GP's "
                                "pseudo-inputs (from k-means centres) to lower its negative log marginal "
                                "likelihood, hyperparameters fixed (pilco-matlab's train.m: 500 line searches; "
                                "0: the k-means centres as they are)")
    cost_width: float | None = Field(None, gt=0, description="default: task.cost_width")

    @model_validator(mode="after")
    def _stall_needs_fresh(self) -> PilcoConfig:
        if self.stall_trials > 0 and self.fresh_starts == 0:
            raise ValueError("stall_trials re-initialises from fresh policies: set fresh_starts >= 1 as well")
        return self


AlgorithmConfig = Annotated[RandomSearchConfig | BOConfig | PilcoConfig | GPMPCConfig | MetaGPMPCConfig
                            | MapElitesConfig | IteConfig, Field(discriminator="kind")]
