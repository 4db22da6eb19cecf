"""GP-MPC in the contract: the algorithm config a user writes and the controller spec a trial runs.

Where it sits: step 1 (a spec's ``algorithm: {kind: gpmpc, ...}``) and step 5 of the loop (the
learner's proposal). GP-MPC (Kamthe & Deisenroth 2018) ships no policy: the learner fits the GP
dynamics model, sends it as a **model artifact** (tensors in safetensors form, stored by the
orchestrator like trial files), and each proposed trial runs a :class:`GPMPCPolicySpec` that names
that artifact by its iteration and sha256; the sim worker fetches it, checks it and plans with it at
every control step (moment-matched prediction over ``horizon`` steps, control bounds, chance
constraints on linear functions of the state), conditioning the GP on each new transition.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, field_validator, model_validator

from schemas.base import Model, Vector

#: Upper bound of one model artifact (bytes, before base64).
MAX_MODEL_BYTES = 16 * 1024 * 1024
#: Defaults of the FITC fit past ``sparse_points`` (pseudo-input and all-data hyperparameter iterations).
GP_INDUCING_ITERS = 30
GP_FULL_DATA_ITERS = 15

ConstraintMode = Literal["chance", "mean", "none"]
#: How far each control step plans: to the end of the trial (``horizon`` the floor), ``horizon`` steps, or
#: ``horizon`` steps and a terminal cost from the guide's remaining controls held fixed.
HorizonMode = Literal["to_end", "fixed", "terminal"]
#: The cost GP-MPC plans with: the task's saturating cost, or the quadratic one on the same maps (the paper's
#: choice in its wall experiment; ``workers.robot_models.planning_cost``).
CostKind = Literal["saturating", "quadratic"]


class StateConstraint(Model):
    """A linear constraint on the state, ``sum_i coeffs[i] * x[i] <= upper``.

    A lower bound ``x[j] >= c`` is ``coeffs = -e_j, upper = -c``. Under ``constraint_mode: chance`` it
    must hold with probability at least ``1 - delta`` under the predicted Gaussian
    (``a^T mu + z sqrt(a^T Sigma a) <= upper``, ``z = Phi^-1(1 - delta)``); under ``mean`` for the mean.
    """

    coeffs: list[float] = Field(min_length=1, max_length=64, description="one coefficient per state dim")
    upper: float

    @field_validator("coeffs")
    @classmethod
    def _finite_coeffs(cls, v: list[float]) -> list[float]:
        if not all(math.isfinite(c) for c in v) or not any(c != 0.0 for c in v):
            raise ValueError("coeffs must be finite and not all zero")
        return v

    @field_validator("upper")
    @classmethod
    def _finite_upper(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("upper must be finite")
        return v


class ModelRef(Model):
    """A model artifact stored by the orchestrator: the learn iteration that made it and its digest."""

    iteration: int = Field(ge=0)
    sha256: str = Field(max_length=64, pattern=r"^[0-9a-f]{64}$")
    size: int = Field(gt=0, le=MAX_MODEL_BYTES, description="bytes")


class LatentPrior(Model):
    """Meta-RL: the belief ``N(mean, diag(var))`` about a robot configuration's latent ``h`` a trial starts from.

    The planner carries ``h`` as static state dims, so the predicted states carry ``cov[x, h]``; every
    ``update_every`` control steps (0: never) the worker re-infers ``q(h)`` from the trial's transitions so
    far with the shared GP fixed, starting from this belief as its prior.
    """

    mean: list[float] = Field(min_length=1, max_length=8)
    var: list[float] = Field(min_length=1, max_length=8)
    update_every: int = Field(5, ge=0, le=1000, description="control steps between online updates of q(h)")

    @field_validator("mean", "var")
    @classmethod
    def _finite(cls, v: list[float]) -> list[float]:
        if not all(math.isfinite(c) for c in v):
            raise ValueError("must be finite")
        return v

    @model_validator(mode="after")
    def _same_length(self) -> LatentPrior:
        if len(self.mean) != len(self.var):
            raise ValueError(f"mean has {len(self.mean)} entries, var {len(self.var)}")
        if not all(1e-12 <= v <= 1e6 for v in self.var):
            raise ValueError("var must lie in [1e-12, 1e6]")
        return self


class GPMPCPolicySpec(Model):
    """The controller one GP-MPC trial runs on the sim worker (built by the learner).

    ``constraints`` already include the task's wall (``task.wall_x``); ``cost_width`` is the width of
    the task's cost the planner minimises in expectation (``cost``: saturating or quadratic). ``mode``,
    ``delta`` and ``max_iters`` are the planner's options: the worker reads them once into the controller's
    ``MPCOptions`` (``workers.sim.gpmpc.planner_options``), whose ``Mode`` is the same ``Literal`` as
    ``ConstraintMode``.
    """

    kind: Literal["gpmpc"] = "gpmpc"
    model: ModelRef
    horizon: int = Field(10, ge=1, le=100, description="control steps planned ahead (to_end: the fewest)")
    mode: ConstraintMode = "chance"
    delta: float = Field(0.05, gt=0, le=0.5)
    constraints: list[StateConstraint] = Field(default_factory=list, max_length=16)
    cost_width: float = Field(gt=0, le=10)
    max_iters: int = Field(3, ge=1, le=1000, description="SQP iterations per control step (3 plans in real time)")
    condition_every: int = Field(1, ge=1, le=1000, description="control steps between GP updates in a trial")
    # the cost planned with
    cost: CostKind = Field("saturating", description="the task's saturating cost or the quadratic one on its maps")
    model_index: int = Field(0, ge=0, le=63, description="which model of a bundle artifact (one per configuration)")
    latent: LatentPrior | None = Field(None, description="meta-RL: the belief about this configuration's latent h")
    guide: list[Vector] | None = Field(
        None, max_length=100_000,
        description="a plan of the whole trial (T x U controls) from the learner's long solve: the worker's "
                    "warm starts follow it (the first solve starts from it, later ones take the step entering "
                    "the horizon from it)")
    # the horizon and real-time iteration
    horizon_mode: HorizonMode = Field(
        "fixed", description="fixed: horizon steps (the default: it learned fastest in benchmarks/gpmpc_cartpole.py); "
                             "to_end: plan max(horizon, T - t) steps at step t; terminal: horizon steps, then the "
                             "guide's remaining controls held fixed as a terminal cost")
    rti: bool = Field(True, description="real-time iteration: prepare the next step's QP after applying a control, "
                                        "solve only that QP when the state arrives")

    @field_validator("guide")
    @classmethod
    def _finite_guide(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        if v is not None and (not v or any(len(row) != len(v[0]) or not row for row in v)):
            raise ValueError("guide must be a non-empty T x U matrix")
        return v


class GPMPCConfig(Model):
    """GP-MPC (Kamthe & Deisenroth 2018): probabilistic MPC with chance constraints on the GP model.

    After each trial the learner fits the GP hyperparameters on all data (an exact GP up to ``sparse_points``
    points; past them a FITC GP on ``sparse_points`` optimised pseudo-inputs, its hyperparameters refined on all
    the data) and ships the model; the worker plans every control step without refitting, conditioning on each
    new transition (exact: a rank-one Cholesky update; FITC: new pseudo-inputs where the variance is high).
    """

    kind: Literal["gpmpc"] = "gpmpc"
    horizon: int = Field(10, ge=1, le=100, description="control steps planned ahead (to_end: the fewest)")
    constraint_mode: ConstraintMode = "chance"
    delta: float = Field(0.05, gt=0, le=0.5, description="allowed probability of violating a constraint")
    constraints: list[StateConstraint] = Field(default_factory=list, max_length=16,
                                               description="state constraints beside the task's wall")
    sparse_points: int = Field(300, ge=10, le=2000, description="exact GP up to this many points (as PILCO), "
                               "past them a FITC GP on this many pseudo-inputs")
    inducing_iters: int = Field(GP_INDUCING_ITERS, ge=0, le=5000, description="FITC: L-BFGS iterations moving the "
                                "pseudo-inputs from their k-means start (0: k-means only)")
    full_data_iters: int = Field(GP_FULL_DATA_ITERS, ge=0, le=5000, description="FITC: L-BFGS iterations refining the "
                                 "hyperparameters on all the data after the subset's restarts (0: the subset's)")
    initial_random_trials: int = Field(1, ge=0, le=100)
    gp_iters: int = Field(150, ge=1, le=5000)
    gp_restarts: int = Field(2, ge=1, le=20)
    max_iters: int = Field(3, ge=1, le=1000, description="SQP iterations per control step (3 plans in real time)")
    condition_every: int = Field(1, ge=1, le=1000)
    guide_iters: int = Field(60, ge=0, le=10_000, description="iterations of the learner's whole-trial plan "
                             "that guides the worker's warm starts (0: no guide)")
    guide_restarts: int = Field(3, ge=1, le=50, description="starts of that plan (the last guide, zero, random)")
    cost_width: float | None = Field(None, gt=0, le=10, description="default: task.cost_width")
    # the worker's horizon and real-time iteration (see GPMPCPolicySpec)
    horizon_mode: HorizonMode = Field("fixed", description="fixed: horizon steps (the default, measured best); "
                                      "to_end: plan to the end of the trial (horizon the floor); terminal: horizon "
                                      "steps + the guide's tail")
    rti: bool = Field(True, description="real-time iteration on the worker (prepare, then feedback)")
    # the cost planned with
    cost: CostKind = Field("saturating", description="the task's saturating cost, or the quadratic one on its maps "
                           "(its expansion at the target: weight / (2 cost_width^2))")


MetaMode = Literal["meta", "independent", "aggregated"]


class MetaGPMPCConfig(Model):
    """Meta-RL across robot configurations (Saemundsson, Hofmann & Deisenroth, UAI 2018) on GP-MPC.

    The experiment's configurations are ``spec.robot_variants`` (or the one ``spec.robot``). ``mode``:

    * ``meta``: one latent-variable sparse variational GP ``f(x, u, h)`` on every configuration's data, with a
      latent ``h_p ~ N(0, I)`` per configuration; each trial plans with its configuration's ``q(h_p)`` as an
      uncertain input and refines it online. With ``spec.model.meta`` the shared GP comes from that named
      model and is not retrained (unless ``retrain``): only each configuration's ``q(h)`` is inferred, and the
      first trials plan from the prior, without random trials.
    * ``independent``: GP-MPC from scratch per configuration (one GP each); ``aggregated``: one GP on all
      configurations' data, without latents. Both are the paper's baselines.

    After each batch (one trial per configuration not yet solved) the learner refits and ships one model
    artifact for the batch; a configuration counts as solved at its first successful trial and gets no more
    trials when ``stop_when_solved``.
    """

    kind: Literal["gpmpc_meta"] = "gpmpc_meta"
    mode: MetaMode = "meta"
    horizon: int = Field(10, ge=1, le=100, description="control steps planned ahead (the reference: 10)")
    constraint_mode: ConstraintMode = "none"
    delta: float = Field(0.05, gt=0, le=0.5)
    constraints: list[StateConstraint] = Field(default_factory=list, max_length=16)
    latent_dim: int = Field(2, ge=1, le=8)
    inducing_points: int = Field(150, ge=10, le=1000, description="inducing points of the latent-variable GP")
    train_iters: int = Field(600, ge=1, le=20_000, description="optimiser steps of the ELBO per learn job")
    mc_samples: int = Field(1, ge=1, le=256, description="Monte Carlo samples of q(h) per datum and step")
    latent_update_every: int = Field(5, ge=0, le=1000, description="control steps between the worker's online "
                                     "updates of q(h) (0: the learner's belief only)")
    retrain: bool = Field(False, description="with spec.model.meta: fit a fresh meta model on this experiment's own "
                          "data instead of keeping the named model's shared GP (the named model's data are not "
                          "pooled: its artifact carries none)")
    initial_random_trials: int = Field(1, ge=0, le=100, description="per configuration, without a meta model")
    stop_when_solved: bool = True
    sparse_points: int = Field(300, ge=10, le=2000, description="the baselines' GPs: exact up to this many points, "
                               "past them FITC on this many pseudo-inputs (as GPMPCConfig)")
    inducing_iters: int = Field(GP_INDUCING_ITERS, ge=0, le=5000, description="as GPMPCConfig.inducing_iters")
    full_data_iters: int = Field(GP_FULL_DATA_ITERS, ge=0, le=5000, description="as GPMPCConfig.full_data_iters")
    gp_iters: int = Field(150, ge=1, le=5000)
    gp_restarts: int = Field(2, ge=1, le=20)
    max_iters: int = Field(3, ge=1, le=1000, description="SQP iterations per control step")
    guide_iters: int = Field(60, ge=0, le=10_000, description="iterations of the learner's whole-trial plan per "
                             "configuration that guides the worker's warm starts (0: no guide)")
    guide_restarts: int = Field(3, ge=1, le=50)
    cost_width: float | None = Field(None, gt=0, le=10, description="default: task.cost_width")
    # the worker's horizon (see GPMPCPolicySpec)
    horizon_mode: HorizonMode = Field("fixed", description="fixed: horizon steps (the default, measured best); "
                                      "to_end: plan to the end of the trial (horizon the floor); terminal: horizon "
                                      "steps + the guide's tail")
