"""GP dynamics from trial files: the data set, the fit and its diagnostics (shared by PILCO and GP-MPC).

Where it sits: step 5 of the loop. A model-based strategy fetches every usable trial's MCAP file through
:class:`~workers.learner.strategies.base.TrialData` (checked and parsed by the learner's one data loader,
:mod:`~workers.learner.strategies.screening`, cached per process by ``(experiment_id, index)``, so each file
crosses the bus once), builds the training set
``[phi(x_t), u_t] -> x_{t+1} - x_t`` and fits one SE-ARD GP per state dimension
(:func:`workers.algorithms.gp.dynamics.train_dynamics`, a FITC sparse GP past ``sparse_threshold``
points); the fit's hyperparameters and per-output marginal likelihoods go into the proposal's
diagnostics. :func:`heldout_nlpd` scores the model the planner used in the newest GP-MPC trial on that trial's
transitions, which it had not seen: the stored artifact the trial named, fetched back from the orchestrator.
:func:`start_of` is the start the planners predict from: the card's, or one fitted to the trials' first states.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from schemas.errors import GplabError
from schemas.gpmpc import GPMPCPolicySpec
from schemas.messages import LearnJob, TrialRecord
from schemas.robots import RobotCard
from workers.algorithms.gp.dynamics import GPDynamics, GPTrainConfig, build_training_data, train_dynamics
from workers.algorithms.gp.moment_matching import se_kernel
from workers.algorithms.gp.online import one_step_nlpd, prequential_nlpd
from workers.learner.strategies import screening
from workers.learner.strategies.base import StrategyError, TrialData
from workers.learner.strategies.seeding import stream_seed
from workers.model_artifacts import model_from_bytes
from workers.robot_models import start_distribution

DTYPE = torch.float64
Tensor = torch.Tensor

def clear_trajectory_cache() -> None:
    """Forget every parsed trajectory (tests)."""
    screening.clear_cache()


def trajectory(experiment_id: str, trial: TrialRecord, data: TrialData) -> tuple[np.ndarray, np.ndarray]:
    """``(states (T+1, S), actions (T, U))`` of a trial, fetched, checked and parsed at most once per process
    (:func:`~workers.learner.strategies.screening.load`).

    Raises:
        StrategyError: the trial's file is quarantined (:func:`~workers.learner.strategies.screening.screen`
            takes such a trial out of the job first).
    """
    loaded = screening.load(experiment_id, trial, data)
    if isinstance(loaded, str):
        raise StrategyError(f"trial {trial.index} of {experiment_id} is quarantined: {loaded}")
    return loaded


def log_marginal_likelihood(inputs: Tensor, targets: Tensor, log_hyp: Tensor) -> Tensor:
    """Exact GP log marginal likelihood per output and datum.

    Args:
        inputs: ``(n, D)``; targets: ``(n, E)``; log_hyp: ``(D + 2, E)``.

    Returns:
        ``(E,)`` values of ``log p(y_e | X) / n``.
    """
    n, d = inputs.shape
    k = se_kernel(inputs, inputs, log_hyp) + torch.exp(2 * log_hyp[d + 1])[:, None, None] * torch.eye(n, dtype=DTYPE)
    chol = torch.linalg.cholesky(k)
    alpha = torch.cholesky_solve(targets.T[:, :, None], chol)[..., 0]
    quad = (targets.T * alpha).sum(-1)
    logdet = 2 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * (quad + logdet + n * math.log(2 * math.pi)) / n


def gp_diagnostics(dyn: GPDynamics, input_names: Sequence[str], output_names: Sequence[str]) -> dict[str, float]:
    """Log hyperparameters (named ``gp_<output>_log_ls_<input>``, ``_log_sf``, ``_log_sn``) and the
    per-datum log marginal likelihood of each output GP (``gp_<output>_mll``) plus their sum."""
    out: dict[str, float] = {}
    d = dyn.input_dim
    hyp = dyn.log_hyp.detach()
    for e, name in enumerate(output_names):
        for j, inp in enumerate(input_names):
            out[f"gp_{name}_log_ls_{inp}"] = float(hyp[j, e])
        out[f"gp_{name}_log_sf"] = float(hyp[d, e])
        out[f"gp_{name}_log_sn"] = float(hyp[d + 1, e])
    try:
        mll = log_marginal_likelihood(dyn.inputs, dyn.targets, hyp)
    except RuntimeError:  # not positive definite in float64: leave the likelihood out
        return out
    for e, name in enumerate(output_names):
        out[f"gp_{name}_mll"] = float(mll[e])
    out["gp_mll"] = float(mll.sum())
    return out


def trajectories(job: LearnJob, trials: Sequence[TrialRecord], data: TrialData) -> tuple[list[Tensor], list[Tensor]]:
    """States ``(T+1, S)`` and actions ``(T, U)`` of each of ``trials`` that holds at least one control step."""
    xs, us = [], []
    for t in trials:
        states, actions = trajectory(job.experiment_id, t, data)
        if actions.shape[0] >= 1:
            xs.append(torch.as_tensor(states, dtype=DTYPE))
            us.append(torch.as_tensor(actions, dtype=DTYPE))
    return xs, us


def start_of(job: LearnJob, robot: RobotCard, usable: Sequence[TrialRecord], data: TrialData) -> tuple[Tensor, Tensor]:
    """The start the planners predict from (:func:`workers.robot_models.start_distribution`): the card's Gaussian,
    or for a task that starts from an environment's reset one fitted to the first states of ``usable`` trials."""
    task = job.spec.task.name
    if robot.task(task).start is not None:
        return start_distribution(robot, task)
    firsts = [states[0] for states, _ in (trajectory(job.experiment_id, t, data) for t in usable) if len(states)]
    try:
        return start_distribution(robot, task, np.array(firsts, dtype=np.float64).reshape(-1, robot.state_dim))
    except ValueError as e:
        raise StrategyError(str(e)) from None


def fit_dynamics(job: LearnJob, robot: RobotCard, usable: Sequence[TrialRecord], data: TrialData, config: GPTrainConfig,
                 stream: str) -> tuple[GPDynamics, int]:
    """Fit the GP dynamics model on every usable trial of ``job``.

    Args:
        job: The learn job (experiment id, seed, iteration).
        robot: The experiment's robot (angle dimensions).
        usable: The trials to learn from.
        data: Accessor of their MCAP files.
        config: GP training settings.
        stream: Name of the random stream of the fit (seeded from the spec's seed and the iteration).

    Returns:
        The model and the number of trials that held at least one control step.

    Raises:
        StrategyError: no usable trial holds a control step.
    """
    xs, us = trajectories(job, usable, data)
    if not xs:
        raise StrategyError(f"{job.spec.algorithm.kind}: no finished trial holds any control step")
    inputs, targets = build_training_data(xs, us, tuple(robot.angle_indices))
    gen = torch.Generator().manual_seed(stream_seed(job.spec.seed, job.iteration, stream))
    return train_dynamics(inputs, targets, gen, config), len(xs)


def input_names(robot: RobotCard) -> list[str]:
    """Names of the GP inputs ``[non-angle states, sin/cos of each angle, actions]``."""
    angles = tuple(robot.angle_indices)
    names = [robot.state_names[j] for j in range(robot.state_dim) if j not in angles]
    for a in angles:
        names += [f"sin_{robot.state_names[a]}", f"cos_{robot.state_names[a]}"]
    return names + list(robot.action_names)


def fit_diagnostics(dyn: GPDynamics, robot: RobotCard, n_trials: int) -> dict[str, float]:
    """The fit's diagnostics for a proposal: hyperparameters, likelihoods, data size (finite values only)."""
    out = gp_diagnostics(dyn, input_names(robot), robot.state_names)
    out.update({"n_points": float(dyn.inputs.shape[0]), "n_trials_used": float(n_trials),
                "gp_sparse": float(dyn.sparse), "gp_support": float(dyn.support.shape[0])})
    if dyn.fit is not None:  # seconds of the hyperparameters and of the inducing inputs; FITC NLML before/after
        out.update({"gp_hyp_seconds": dyn.fit.hyp_seconds, "gp_inducing_seconds": dyn.fit.inducing_seconds})
        if dyn.fit.full_data_nlml is not None:  # the hyperparameters' all-data refinement (per datum, penalised)
            before, after = dyn.fit.full_data_nlml
            out.update({"gp_full_nlml_before": before, "gp_full_nlml_after": after})
        if dyn.fit.inducing is not None:
            found = dyn.fit.inducing
            out.update({"fitc_nlml_before": found.nlml_before, "fitc_nlml_after": found.nlml_after,
                        "fitc_evaluations": float(found.evaluations), "fitc_failed": float(found.failed)})
    return {k: v for k, v in out.items() if math.isfinite(v)}


def _shipped_model(job: LearnJob, spec: GPMPCPolicySpec, data: TrialData) -> GPDynamics | None:
    """The model artifact a trial named, fetched back and checked against its digest (``None``: not available)."""
    if data.fetch_model is None:
        return None
    try:
        art = model_from_bytes(data.fetch_model(job.experiment_id, spec.model.iteration), spec.model)
    except (GplabError, TimeoutError, OSError):
        return None
    model = art.models[spec.model_index] if spec.model_index < len(art.models) else None
    return model if isinstance(model, GPDynamics) else None


def heldout_nlpd(job: LearnJob, robot: RobotCard, usable: Sequence[TrialRecord], data: TrialData,
                 current: GPDynamics) -> dict[str, float]:
    """One-step NLPD of the model the planner used in the newest trial, on that trial's transitions.

    The newest usable trial, when it ran a GP-MPC controller without a latent prior, is scored with the model
    its spec named: its stored artifact (``TrialData.fetch_model``; ``model_nlpd_source`` 1). When the learner
    cannot fetch it, a refit-free stand-in takes its place (``model_nlpd_source`` 0): this fit's hyperparameters
    and support on the data without that trial (the hyperparameters have seen it, so the figure is optimistic).
    ``model_nlpd_heldout`` is prequential, as the planner had it: each transition is predicted by the model
    conditioned on the trial's earlier transitions (every ``condition_every`` steps, exactly as the worker
    conditions); ``model_nlpd_static`` is the model without them. Both are means over transitions of the mean
    over state dims of ``-log N(dx | mu, var + sn^2)``, raw target units.

    Returns:
        ``{}`` when the newest trial did not plan with a GP (a random trial, a meta-RL trial), else the two
        figures, ``model_nlpd_source``, ``model_nlpd_trial`` (its index), ``model_nlpd_points`` (the scored
        model's training points) and ``model_nlpd_sparse``.
    """
    if not usable:
        return {}
    newest = max(usable, key=lambda t: t.index)
    spec = newest.spec.policy
    if not isinstance(spec, GPMPCPolicySpec) or spec.latent is not None:
        return {}
    states, actions = trajectory(job.experiment_id, newest, data)
    if actions.shape[0] < 1:
        return {}
    x, y = build_training_data(torch.as_tensor(states, dtype=DTYPE), torch.as_tensor(actions, dtype=DTYPE),
                               tuple(robot.angle_indices))
    model, source = _shipped_model(job, spec, data), 1.0
    if model is None or model.input_dim != x.shape[1] or model.output_dim != y.shape[1]:
        k = x.shape[0]
        if current.inputs.shape[0] <= k or not torch.equal(current.inputs[-k:], x):
            return {}
        model = GPDynamics.from_data(current.inputs[:-k], current.targets[:-k], current.log_hyp,
                                     current.support if current.sparse else None)
        source = 0.0
    pre = float(prequential_nlpd(model, x, y, every=spec.condition_every).mean())
    static = float(one_step_nlpd(model, x, y).mean())
    return {"model_nlpd_heldout": pre, "model_nlpd_static": static, "model_nlpd_source": source,
            "model_nlpd_trial": float(newest.index), "model_nlpd_points": float(model.inputs.shape[0]),
            "model_nlpd_sparse": float(model.sparse)}
