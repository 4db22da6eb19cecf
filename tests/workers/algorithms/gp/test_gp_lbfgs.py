"""The GP hyperparameter fit by L-BFGS: at least as good a marginal likelihood as Adam's, in fewer steps."""

from __future__ import annotations

import pytest
import torch
from pydantic import ValidationError

from schemas.algorithms import PilcoConfig
from workers.algorithms.gp.dynamics import GPDynamics, GPTrainConfig, train_dynamics
from workers.algorithms.gp.moment_matching import se_kernel

DT = torch.float64


def _nlml(model: GPDynamics) -> torch.Tensor:
    """Exact negative log marginal likelihood per output (raw units, without the hyperparameter curb)."""
    x, y, lh = model.inputs, model.targets, model.log_hyp
    n, d = x.shape
    k = se_kernel(x, x, lh) + torch.exp(2 * lh[d + 1])[:, None, None] * torch.eye(n, dtype=DT)
    chol = torch.linalg.cholesky(k)
    alpha = torch.cholesky_solve(y.T[:, :, None], chol)
    return 0.5 * (y.T[:, :, None] * alpha).sum((1, 2)) + torch.log(torch.diagonal(chol, dim1=1, dim2=2)).sum(-1)


def test_lbfgs_reaches_a_marginal_likelihood_no_worse_than_adam_in_a_third_of_the_steps() -> None:
    g = torch.Generator().manual_seed(2)
    x = 2 * torch.rand(70, 3, generator=g, dtype=DT) - 1
    y = torch.stack([torch.sin(3 * x[:, 0]) * x[:, 1], x[:, 2] ** 2 - 0.5 * x[:, 0]], 1)
    y = y + 0.02 * torch.randn(70, 2, generator=g, dtype=DT)
    adam = train_dynamics(x, y, torch.Generator().manual_seed(0), GPTrainConfig(iterations=150, restarts=2))
    lbfgs = train_dynamics(x, y, torch.Generator().manual_seed(0),
                           GPTrainConfig(iterations=50, restarts=2, optimizer="lbfgs"))
    assert bool(torch.isfinite(lbfgs.log_hyp).all())
    assert torch.all(_nlml(lbfgs) <= _nlml(adam) + 0.5)
    noise = torch.exp(lbfgs.log_hyp[-1])
    assert torch.all((noise > 0.005) & (noise < 0.08))  # the noise level it was given, 0.02, give or take


def test_the_pilco_config_names_the_optimiser() -> None:
    assert PilcoConfig().gp_optimizer == "adam"
    assert PilcoConfig(gp_optimizer="lbfgs").gp_optimizer == "lbfgs"
    with pytest.raises(ValidationError, match="gp_optimizer"):
        PilcoConfig(gp_optimizer="sgd")
