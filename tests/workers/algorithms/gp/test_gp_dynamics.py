"""Training-data layout, hyperparameter fitting and the sparse predictor of gp_dynamics."""

from __future__ import annotations

import pytest
import torch

from workers.algorithms.gp.dynamics import GPDynamics, GPTrainConfig, build_training_data, train_dynamics
from workers.algorithms.gp.moment_matching import moment_match

DT = torch.float64
FAST = GPTrainConfig(iterations=80, restarts=2, lr=0.08)




def _fn(x: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.sin(2 * x[:, 0]) * x[:, 1], 0.5 * x[:, 0] - torch.cos(x[:, 1])], 1)


def test_build_training_data_layout() -> None:
    states = torch.tensor([[0.0, 1.0, 0.5, 2.0], [0.1, 1.1, 0.7, 2.2], [0.3, 1.0, 1.0, 2.1]], dtype=DT)
    actions = torch.tensor([[0.5], [-0.5]], dtype=DT)
    x, y = build_training_data([states, states], [actions, actions], angle_idx=[2])
    assert x.shape == (4, 6) and y.shape == (4, 4)
    row = torch.tensor([0.0, 1.0, 2.0, torch.sin(torch.tensor(0.5)), torch.cos(torch.tensor(0.5)), 0.5], dtype=DT)
    assert torch.allclose(x[0], row)
    assert torch.allclose(y[1], states[2] - states[1])


def test_build_training_data_errors() -> None:
    with pytest.raises(ValueError, match=r"states \(T\+1, S\)"):
        build_training_data(torch.zeros(3, 2, dtype=DT), torch.zeros(3, 1, dtype=DT))
    with pytest.raises(ValueError, match="angle_idx"):
        build_training_data(torch.zeros(3, 2, dtype=DT), torch.zeros(2, 1, dtype=DT), angle_idx=[5])
    with pytest.raises(ValueError, match="as many"):
        build_training_data([torch.zeros(3, 2, dtype=DT)], [])


def test_training_recovers_known_function() -> None:
    g = torch.Generator().manual_seed(0)
    x = 2 * torch.rand(80, 2, generator=g, dtype=DT) - 1
    y = _fn(x) + 0.01 * torch.randn(80, 2, generator=g, dtype=DT)
    model = train_dynamics(x, y, g, FAST)
    assert model.log_hyp.shape == (4, 2) and not model.sparse
    xt = 1.6 * torch.rand(200, 2, generator=g, dtype=DT) - 0.8
    mean, var = model.predict(xt)
    assert (mean - _fn(xt)).pow(2).mean().sqrt() < 0.05
    assert torch.all(var > 0)
    noise = torch.exp(model.log_hyp[-1])
    assert torch.all(noise < 0.05) and torch.all(noise >= 1e-3 * y.std(0) * (1 - 1e-9))
    assert torch.all(torch.exp(model.log_hyp[2] - model.log_hyp[3]) <= 500 * (1 + 1e-9))
    # the cached predictor agrees with the reference moment matching at a point mass
    m0, s0 = xt[0], torch.zeros(2, 2, dtype=DT)
    ref = moment_match(x, y, model.log_hyp, m0, s0)
    for a, b in zip(model.moments(m0, s0), ref, strict=True):
        assert torch.allclose(a, b, atol=1e-8)


def test_sparse_variant_close_to_exact() -> None:
    g = torch.Generator().manual_seed(1)
    x = 2 * torch.rand(400, 2, generator=g, dtype=DT) - 1
    y = _fn(x) + 0.01 * torch.randn(400, 2, generator=g, dtype=DT)
    cfg = GPTrainConfig(iterations=80, restarts=1, lr=0.08, sparse_threshold=150, n_inducing=60)
    sparse = train_dynamics(x, y, g, cfg)
    assert sparse.sparse and sparse.support.shape == (60, 2) and sparse.iK.shape == (2, 60, 60)
    exact = GPDynamics.from_data(x, y, sparse.log_hyp)
    xt = 1.6 * torch.rand(100, 2, generator=g, dtype=DT) - 0.8
    ms, vs = sparse.predict(xt)
    me, _ = exact.predict(xt)
    assert (ms - me).pow(2).mean().sqrt() < 0.03
    assert (ms - _fn(xt)).pow(2).mean().sqrt() < 0.05
    assert torch.all(vs > -1e-9)
    m, s = torch.tensor([0.1, -0.2], dtype=DT), 0.05 * torch.eye(2, dtype=DT)
    (a, sa, va), (b, sb, vb) = sparse.moments(m, s), exact.moments(m, s)
    assert torch.allclose(a, b, atol=0.02) and torch.allclose(sa, sb, atol=0.01) and torch.allclose(va, vb, atol=0.1)


def test_training_shape_errors() -> None:
    g = torch.Generator().manual_seed(2)
    with pytest.raises(ValueError, match="inputs"):
        train_dynamics(torch.zeros(5, 2, dtype=DT), torch.zeros(4, 1, dtype=DT), g, FAST)
    model = train_dynamics(torch.randn(10, 2, generator=g, dtype=DT), torch.randn(10, 1, generator=g, dtype=DT),
                           g, GPTrainConfig(iterations=5, restarts=1))
    with pytest.raises(ValueError, match=r"x must be \(N, 2\)"):
        model.predict(torch.zeros(3, dtype=DT))
    with pytest.raises(ValueError, match="m must have shape"):
        model.moments(torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT))
