"""Meta-RL on GP-MPC (``algorithm.kind == "gpmpc_meta"``, step 5 of the loop) across robot configurations.

Saemundsson, Hofmann & Deisenroth, "Meta Reinforcement Learning with Latent Variable Gaussian
Processes" (UAI 2018). The experiment's configurations are ``spec.robot_variants`` (each trial names its
``variant``; the worker simulates that configuration). Every learn job:

1. sorts the usable trials by configuration; a configuration is *solved* at its first successful trial
   and, with ``stop_when_solved``, gets no more trials; the experiment stops when every one is solved;
2. proposes random trials for configurations without data, unless the experiment starts from a named meta
   model (``spec.model.meta``), whose first trials plan straight away from the population of its training
   configurations' latents (:func:`population_prior`; an
   ``aggregated`` experiment with a named model plans at once too, on that model's training data pooled
   with its own);
3. fits the model of its ``mode`` — ``meta``: one latent-variable sparse variational GP
   (:func:`workers.algorithms.meta.lvgp.train_lvgp`) over every configuration's data, or with a named base model
   the shared GP fixed and only each configuration's ``q(h)`` inferred
   (:func:`workers.algorithms.meta.lvgp.infer_latent`); ``independent``: one GP per configuration;
   ``aggregated``: one GP on all data, no latent;
4. ships one bundle artifact (:func:`workers.model_artifacts.bundle_to_bytes`) and one GP-MPC trial per
   unsolved configuration, with its ``model_index`` and, for ``meta``, its belief ``q(h_p)``
   (:class:`~schemas.gpmpc.LatentPrior`), which the worker refines online during the trial.

The proposal's ``predictions`` hold the first configuration's first plan and, in mode ``meta``, the latent
embeddings (mean and variance of each ``q(h_p)`` with the configuration's parameters), a
:class:`~schemas.predictions.LatentPlan`; its diagnostics the per-configuration
success so far. Randomness comes only from generators seeded from ``(spec.seed, iteration)``.
"""

from __future__ import annotations

import base64
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from robots.cards import card_for
from schemas.gpmpc import GPMPCPolicySpec, LatentPrior, MetaGPMPCConfig
from schemas.messages import LearnJob, Proposal, TrialRecord
from schemas.predictions import FirstPlan, LatentEmbeddings, LatentPlan, NoPredictions, Predictions
from schemas.robots import RobotCard
from schemas.specs import RandomPolicySpec, TrialSpec
from workers.algorithms.gp.dynamics import GPDynamics, GPTrainConfig, build_training_data, train_dynamics
from workers.algorithms.gp.sparse_dynamics import SparseGPDynamics
from workers.algorithms.meta.lvgp import LatentGP, LVGPConfig, infer_latent, train_lvgp
from workers.algorithms.mpc import MPCOptions, lift_constraint, lift_cost, solve_mpc
from workers.learner.strategies.base import Strategy, StrategyError, TrialData
from workers.learner.strategies.dynamics import trajectories
from workers.learner.strategies.gpmpc import first_window, plan_report, whole_trial_plan
from workers.learner.strategies.observations import is_usable
from workers.learner.strategies.seeding import stream_seed, trial_seeds
from workers.model_artifacts import LatentLayout, bundle_to_bytes, model_from_bytes, model_ref
from workers.robot_models import initial, model_problem, planning_constraint, saturating_cost, task_constraints

DTYPE = torch.float64
Tensor = torch.Tensor


def variant_of(trial: TrialRecord) -> int:
    """The configuration a trial ran (0 where the spec has no variants)."""
    v = getattr(trial.spec, "variant", None)
    return 0 if v is None else int(v)


def variant_label(spec: Any, p: int) -> str:
    """``pole_mass=0.4,pole_length=0.6`` for variant ``p`` (``default`` without variants)."""
    variants = spec.robot_variants or []
    if not variants:
        return "default"
    return ",".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in sorted(variants[p].items()))


@dataclass(frozen=True)
class Configs:
    """The experiment's configurations: robots, usable trials and whether each is solved."""

    robots: tuple[RobotCard, ...]
    trials: tuple[tuple[TrialRecord, ...], ...]
    solved: tuple[bool, ...]
    labels: tuple[str, ...]

    @classmethod
    def of(cls, job: LearnJob) -> Configs:
        spec = job.spec
        n = len(spec.robot_variants) if spec.robot_variants else 1
        robots = tuple(card_for(spec.robot_for(p if spec.robot_variants else None)) for p in range(n))
        usable = [t for t in job.trials if is_usable(t)]
        trials = tuple(tuple(t for t in usable if variant_of(t) == p) for p in range(n))
        solved = tuple(any(t.result is not None and t.result.success for t in ts) for ts in trials)
        return cls(robots, trials, solved, tuple(variant_label(spec, p) for p in range(n)))


def _data(job: LearnJob, trials: Sequence[TrialRecord], robot: RobotCard, data: TrialData) -> tuple[Tensor, Tensor]:
    xs, us = trajectories(job, trials, data)
    if not xs:
        d = robot.state_dim + len(robot.angle_indices) + robot.action_dim
        return torch.zeros(0, d, dtype=DTYPE), torch.zeros(0, robot.state_dim, dtype=DTYPE)
    return build_training_data(xs, us, tuple(robot.angle_indices))


class MetaGPMPCStrategy(Strategy[MetaGPMPCConfig]):
    """Meta-RL with a latent-variable GP (or the independent/aggregated baselines) planning with GP-MPC."""

    config_type = MetaGPMPCConfig
    reads_trial_files = True

    def propose_for(self, job: LearnJob, config: MetaGPMPCConfig, data: TrialData | None) -> Proposal:
        """One trial per unsolved configuration (random ones first where there is no data and no meta model).

        Raises:
            StrategyError: the robot has no model entry, or there is data to learn from and no accessor.
        """
        card = card_for(job.spec.robot)
        if (problem := model_problem(card, job.spec.task.name, "gpmpc_meta")) is not None:
            raise StrategyError(problem)
        if card.task(job.spec.task.name).start is None:
            raise StrategyError(f"gpmpc_meta plans every configuration from the card's start; task "
                                f"{job.spec.task.name!r} of {card.name} starts from the environment's reset (pilco "
                                "and gpmpc fit one to the trials' first states)")
        cfg = Configs.of(job)
        todo = [p for p, done in enumerate(cfg.solved) if not (config.stop_when_solved and done)]
        if not todo or job.remaining_trials == 0:
            why = "every configuration is solved" if not todo else "trial budget spent"
            return Proposal(iteration=job.iteration, trials=[], stop=True, message=f"gpmpc_meta: {why}",
                            diagnostics=_success(cfg))
        todo = todo[: job.remaining_trials]
        base = job.base_model if config.mode != "independent" else None
        if base is None:
            random_for = [p for p in todo if sum(isinstance(t.spec.policy, RandomPolicySpec) for t in cfg.trials[p])
                          < config.initial_random_trials or not cfg.trials[p]]
            if random_for:
                return self._random(job, random_for, cfg)
        if data is None:
            raise StrategyError("gpmpc_meta needs the trial trajectories (a TrialData accessor)")
        return self._learn(job, config, cfg, todo, data, base)

    def _random(self, job: LearnJob, todo: list[int], cfg: Configs) -> Proposal:
        seeds = trial_seeds(job.spec.seed, job.iteration, len(todo))
        trials = [TrialSpec(policy=RandomPolicySpec(), seed=s, iteration=job.iteration, variant=self._v(job, p))
                  for p, s in zip(todo, seeds, strict=True)]
        return Proposal(iteration=job.iteration, trials=trials, diagnostics=_success(cfg),
                        message=f"gpmpc_meta: random trials of {len(todo)} configuration(s) "
                                f"(iteration {job.iteration})")

    @staticmethod
    def _v(job: LearnJob, p: int) -> int | None:
        return p if job.spec.robot_variants else None

    def _learn(self, job: LearnJob, config: MetaGPMPCConfig, cfg: Configs, todo: list[int], data: TrialData,
               base: Any) -> Proposal:
        t0 = time.perf_counter()
        robot0 = cfg.robots[0]
        sets = [_data(job, cfg.trials[p], cfg.robots[p], data) for p in range(len(cfg.robots))]
        diag = _success(cfg)
        latents: tuple[Tensor, Tensor] | None = None
        layout: LatentLayout | None = None
        if config.mode == "meta":
            shared, latents, layout, extra = self._meta_model(job, config, sets, data, base, todo)
            models: list[Any] = [shared]
            index = dict.fromkeys(todo, 0)
            diag.update(extra)
        elif config.mode == "aggregated":
            x = torch.cat([s[0] for s in sets])
            y = torch.cat([s[1] for s in sets])
            if base is not None:  # pool the named model's training data with this experiment's
                base_gp = model_from_bytes(data.model(base)).dynamics
                if not isinstance(base_gp, GPDynamics) or base_gp.input_dim != x.shape[1]:
                    raise StrategyError(f"model {base.name!r} is not an aggregated GP of this robot's inputs")
                x, y = torch.cat([base_gp.inputs, x]), torch.cat([base_gp.targets, y])
                diag["base_points"] = float(base_gp.inputs.shape[0])
            models, index = [self._gp(job, config, x, y, "meta.aggregated")], dict.fromkeys(todo, 0)
        else:
            models, index = [], {}
            for p in todo:
                index[p] = len(models)
                models.append(self._gp(job, config, *sets[p], f"meta.independent.{p}"))
        t_fit = time.perf_counter()
        blob = bundle_to_bytes(models, robot0.state_dim, robot0.angle_indices, layout)
        ref = model_ref(blob, job.iteration)
        width = config.cost_width if config.cost_width is not None else job.spec.task.cost_width
        constraints = [*config.constraints, *task_constraints(robot0, job.spec.task)]
        seeds = trial_seeds(job.spec.seed, job.iteration, len(todo))
        trials, first = [], None
        for p, seed in zip(todo, seeds, strict=True):
            prior = None
            if latents is not None:
                prior = LatentPrior(mean=latents[0][p].tolist(), var=latents[1][p].clamp(1e-12, 1e6).tolist(),
                                    update_every=config.latent_update_every)
            guide, plan = self._plan(job, config, cfg.robots[p], models[index[p]], prior, width, constraints)
            first = first if first is not None else plan
            spec = GPMPCPolicySpec(model=ref, horizon=config.horizon, mode=config.constraint_mode, delta=config.delta,
                                   constraints=constraints, cost_width=width, max_iters=config.max_iters,
                                   model_index=index[p], latent=prior,
                                   guide=None if guide is None else guide.controls.tolist(),
                                   horizon_mode=config.horizon_mode)
            trials.append(TrialSpec(policy=spec, seed=seed, iteration=job.iteration, variant=self._v(job, p)))
        t_plan = time.perf_counter()
        diag.update({"fit_seconds": t_fit - t0, "plan_seconds": t_plan - t_fit, "learn_seconds": t_plan - t0,
                     "model_bytes": float(len(blob)), "n_points": float(sum(s[0].shape[0] for s in sets)),
                     "configurations_planned": float(len(todo))})
        predictions: Predictions = NoPredictions()
        if first is not None:
            plan = robot_state_only(plan_report(first, robot0.dt, robot0.state_names), robot0.state_dim)
            predictions = plan if latents is None else LatentPlan.model_validate({
                **plan.model_dump(), "kind": "latent-plan", "latents": LatentEmbeddings(
                    means=latents[0].tolist(), vars=latents[1].tolist(), labels=list(cfg.labels),
                    solved=list(cfg.solved))})
        where = "the named model's shared GP" if base is not None and not config.retrain else "a fresh fit"
        return Proposal(
            iteration=job.iteration, trials=trials, diagnostics={k: v for k, v in diag.items() if v == v},
            message=(f"gpmpc_meta ({config.mode}): {len(todo)} configuration(s) unsolved of {len(cfg.robots)}, "
                     f"{'meta-GP from ' + where if config.mode == 'meta' else str(len(models)) + ' GP(s)'} "
                     f"(iteration {job.iteration})"),
            expected_cost_after=None if first is None else first.expected_cost,
            predictions=predictions, model_b64=base64.b64encode(blob).decode())

    def _gp(self, job: LearnJob, config: MetaGPMPCConfig, x: Tensor, y: Tensor, stream: str) -> Any:
        if x.shape[0] == 0:
            raise StrategyError("gpmpc_meta: a configuration to plan for has no transitions to learn from")
        gen = torch.Generator().manual_seed(stream_seed(job.spec.seed, job.iteration, stream))
        gp_config = GPTrainConfig(iterations=config.gp_iters, restarts=config.gp_restarts,
                                  sparse_threshold=config.sparse_points, n_inducing=config.sparse_points,
                                  inducing_iters=config.inducing_iters, full_data_iters=config.full_data_iters)
        return train_dynamics(x, y, gen, gp_config)

    def _meta_model(self, job: LearnJob, config: MetaGPMPCConfig, sets: list[tuple[Tensor, Tensor]],
                    data: TrialData, base: Any, todo: list[int]
                    ) -> tuple[SparseGPDynamics, tuple[Tensor, Tensor], LatentLayout, dict[str, float]]:
        robot = card_for(job.spec.robot)
        insert_at = robot.state_dim - len(robot.angle_indices)
        gen = torch.Generator().manual_seed(stream_seed(job.spec.seed, job.iteration, "meta.lvgp"))
        extra: dict[str, float] = {}
        if base is not None and not config.retrain:
            art = model_from_bytes(data.model(base))
            if art.latent is None or not isinstance(art.dynamics, SparseGPDynamics):
                raise StrategyError(f"model {base.name!r} is not a meta-RL model (it has no latent inputs)")
            if art.latent.dim != config.latent_dim or art.latent.insert_at != insert_at:
                raise StrategyError(f"model {base.name!r} has {art.latent.dim} latent dim(s) at input "
                                    f"{art.latent.insert_at}; this experiment needs {config.latent_dim} at {insert_at}")
            shared = art.dynamics
            noise = torch.exp(2 * shared.log_hyp[-1])
            means, variances = [], []
            t0 = time.perf_counter()
            prior_m, prior_v = population_prior(art.latent)
            extra.update({f"prior_mean_{i}": float(v) for i, v in enumerate(prior_m)})
            extra.update({f"prior_std_{i}": float(v) ** 0.5 for i, v in enumerate(prior_v)})
            for x, y in sets:
                m, v = infer_latent(shared, x, y, insert_at, noise, prior_m, prior_v, gen)
                means.append(m)
                variances.append(v)
            extra["latent_inference_seconds"] = time.perf_counter() - t0
            return shared, (torch.stack(means), torch.stack(variances)), LatentLayout(
                config.latent_dim, insert_at, torch.stack(means), torch.stack(variances)), extra
        x = torch.cat([s[0] for s in sets])
        y = torch.cat([s[1] for s in sets])
        tasks = torch.cat([torch.full((s[0].shape[0],), p, dtype=torch.int64) for p, s in enumerate(sets)])
        lv_config = LVGPConfig(latent_dim=config.latent_dim, n_inducing=config.inducing_points,
                               iterations=config.train_iters, mc_samples=config.mc_samples)
        t0 = time.perf_counter()
        fit: LatentGP = train_lvgp(x, y, tasks, len(sets), insert_at, lv_config, gen)
        extra.update({"lvgp_seconds": time.perf_counter() - t0, "lvgp_elbo": float(fit.elbo)})
        for p in range(len(sets)):
            for i in range(config.latent_dim):
                extra[f"latent_mean_{p}_{i}"] = float(fit.latent_mean[p, i])
        return fit.dynamics, (fit.latent_mean, fit.latent_var), LatentLayout(
            config.latent_dim, insert_at, fit.latent_mean, fit.latent_var), extra

    def _plan(self, job: LearnJob, config: MetaGPMPCConfig, robot: RobotCard, dyn: Any, prior: LatentPrior | None,
              width: float, constraints: list[Any]) -> tuple[Any, Any]:
        """The guide (whole-trial plan) and the first receding-horizon plan of one configuration."""
        m0, s0 = initial(robot, job.spec.task.name)
        cost = saturating_cost(robot, job.spec.task.name, width)
        rows = planning_constraint(constraints if config.constraint_mode != "none" else [], robot.state_dim)
        if prior is not None:
            lm, lv = torch.tensor(prior.mean, dtype=DTYPE), torch.tensor(prior.var, dtype=DTYPE)
            m0 = torch.cat([m0, lm])
            s0 = torch.block_diag(s0, torch.diag(lv))  # type: ignore[no-untyped-call]
            cost = lift_cost(cost, len(prior.mean))  # type: ignore[assignment]
            rows = None if rows is None else lift_constraint(rows, len(prior.mean))
        low = torch.as_tensor(robot.action_low, dtype=DTYPE)
        high = torch.as_tensor(robot.action_high, dtype=DTYPE)
        guide = None
        steps = job.spec.task.steps(robot.dt)
        if config.guide_iters > 0:
            guide = whole_trial_plan(job, config, dyn, robot.angle_indices, cost,  # type: ignore[arg-type]
                                     steps, low, high, rows, m0, s0)
        h0, warm, tail = first_window(config.horizon, config.horizon_mode, steps, guide)
        options = MPCOptions(mode=config.constraint_mode, delta=config.delta, max_iters=config.max_iters)
        plan = solve_mpc(m0, s0, dyn, robot.angle_indices, cost, h0, low, high, rows, options,
                         warm_start=warm, tail=tail)
        return guide, plan


def population_prior(layout: LatentLayout) -> tuple[Tensor, Tensor]:
    """The belief about a configuration the model has not seen: ``N(mean, diag var)`` fitted to the training
    configurations' ``q(h_p)`` (the mean of their means; the spread of the means plus their mean variance),
    or the model's prior ``N(0, I)`` when fewer than two were stored.

    The ELBO fixes the latents' scale only weakly (a lengthscale on ``h`` can absorb it), so trained means
    spread over a few tenths while ``N(0, I)`` would put a new configuration far outside every one the GP
    has seen; the population's spread says "like the training configurations" at the scale the GP uses.
    """
    if layout.train_mean is None or layout.train_var is None or layout.train_mean.shape[0] < 2:
        return torch.zeros(layout.dim, dtype=DTYPE), torch.ones(layout.dim, dtype=DTYPE)
    means = layout.train_mean
    var = means.var(dim=0, unbiased=True) + layout.train_var.mean(dim=0)
    return means.mean(dim=0), var.clamp(1e-8, 1e6)


def robot_state_only(report: FirstPlan, sdim: int) -> FirstPlan:
    """A plan report cut to the robot's ``sdim`` state dims (a meta-RL plan's state carries ``h`` after them)."""
    assert report.covs is not None and report.stds is not None  # plan_report sends both
    return FirstPlan.model_validate({
        **report.model_dump(), "means": [row[:sdim] for row in report.means],
        "stds": [row[:sdim] for row in report.stds],
        "covs": [[row[:sdim] for row in cov[:sdim]] for cov in report.covs]})


def _success(cfg: Configs) -> dict[str, float]:
    out = {f"solved_{p}": float(s) for p, s in enumerate(cfg.solved)}
    out["configurations_solved"] = float(sum(cfg.solved))
    out["configurations"] = float(len(cfg.solved))
    return out
