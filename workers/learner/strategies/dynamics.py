"""GP dynamics from trial files: the data set, the fit and its diagnostics (shared by PILCO and GP-MPC).

Where it sits: step 5 of the loop. A model-based strategy fetches every usable trial's MCAP file through
:class:`~workers.learner.strategies.base.TrialData` (parsed trajectories are cached per process by
``(experiment_id, index)``, so each file crosses the bus once), builds the training set
``[phi(x_t), u_t] -> x_{t+1} - x_t`` and fits one SE-ARD GP per state dimension
(:func:`workers.algorithms.gp.dynamics.train_dynamics`, a FITC sparse GP past ``sparse_threshold``
points); the fit's hyperparameters and per-output marginal likelihoods go into the proposal's
diagnostics.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from schemas.messages import LearnJob, TrialRecord
from schemas.robots import RobotCard
from workers.algorithms.gp.dynamics import GPDynamics, GPTrainConfig, build_training_data, train_dynamics
from workers.algorithms.gp.moment_matching import se_kernel
from workers.cache import ArtifactCache
from workers.learner.strategies.base import StrategyError, TrialData
from workers.learner.strategies.seeding import stream_seed
from workers.recording import read_trial_mcap

DTYPE = torch.float64
Tensor = torch.Tensor

_CACHE_SIZE = 4096
_TRAJECTORIES: ArtifactCache[tuple[str, int], tuple[np.ndarray, np.ndarray]] = ArtifactCache(_CACHE_SIZE)


def clear_trajectory_cache() -> None:
    """Forget every parsed trajectory (tests)."""
    _TRAJECTORIES.clear()


def trajectory(experiment_id: str, index: int, data: TrialData) -> tuple[np.ndarray, np.ndarray]:
    """``(states (T+1, S), actions (T, U))`` of a trial, fetched and parsed at most once per process."""
    def parse() -> tuple[np.ndarray, np.ndarray]:
        parsed = read_trial_mcap(data.mcap(index)).trajectory
        states = np.asarray(parsed.states, dtype=np.float64)
        actions = np.asarray(parsed.actions, dtype=np.float64)
        return states[: actions.shape[0] + 1], actions

    return _TRAJECTORIES.get((experiment_id, index), parse)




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
        states, actions = trajectory(job.experiment_id, t.index, data)
        if actions.shape[0] >= 1:
            xs.append(torch.as_tensor(states, dtype=DTYPE))
            us.append(torch.as_tensor(actions, dtype=DTYPE))
    return xs, us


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
        if dyn.fit.inducing is not None:
            found = dyn.fit.inducing
            out.update({"fitc_nlml_before": found.nlml_before, "fitc_nlml_after": found.nlml_after,
                        "fitc_evaluations": float(found.evaluations), "fitc_failed": float(found.failed)})
    return {k: v for k, v in out.items() if math.isfinite(v)}
