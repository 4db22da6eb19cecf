"""The GP predictor in moment-matching form: one implementation for every GP dynamics model.

Place in the loop: whatever made the model (``dynamics.train_dynamics`` for the exact and FITC GPs of
PILCO and GP-MPC, ``meta.lvgp.export_dynamics`` for meta-RL's sparse variational GP), the planners see
it through the same four tensors, ``log_hyp`` ``(D + 2, E)``, ``support`` ``(M, D)``, ``beta`` ``(M, E)``
and ``iK`` ``(E, M, M)``, and the same two calls: ``predict`` at points (the monitoring's slices, the
online latent inference) and ``moments`` at a Gaussian input (``moment_matching.moment_match_precomputed``,
the step of every long-term prediction). :class:`GPPredictor` gives both to :class:`~workers.algorithms.gp.
dynamics.GPDynamics` and :class:`~workers.algorithms.gp.sparse_dynamics.SparseGPDynamics`;
:class:`DynamicsModel` is what a planner asks of a model (``pilco.policy_search``, ``mpc``).
"""

from __future__ import annotations

import functools
from typing import Protocol

import torch

from workers.algorithms.gp.moment_matching import moment_match_precomputed, se_kernel
from workers.algorithms.gp.pair_sums import pair_weights

Tensor = torch.Tensor
DTYPE = torch.float64


class DynamicsModel(Protocol):
    """What a planner needs from a dynamics model: moment matching at a Gaussian input."""

    def moments(self, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]: ...


def check_float64(tensors: dict[str, Tensor]) -> None:
    """Every tensor of a model's ``to_tensors`` form must be float64 and finite (``ValueError`` naming it)."""
    for name, t in tensors.items():
        if not isinstance(t, Tensor) or t.dtype != DTYPE:
            kind = t.dtype if isinstance(t, Tensor) else type(t).__name__
            raise ValueError(f"{name} must be a float64 tensor, got {kind}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} has non-finite values")


def predict_on_support(x: Tensor, support: Tensor, beta: Tensor, ik: Tensor, log_hyp: Tensor) -> tuple[Tensor, Tensor]:
    """Mean ``k(x, Z) beta`` ``(N, E)`` and latent variance ``sf^2 - k(x, Z) iK k(Z, x)`` ``(N, E)`` of a GP in
    moment-matching form (exact, FITC or an exported sparse variational GP) at points ``x`` ``(N, D)``."""
    d = support.shape[1]
    if x.dim() != 2 or x.shape[1] != d:
        raise ValueError(f"x must be (N, {d}), got {tuple(x.shape)}")
    ks = se_kernel(x, support, log_hyp)
    mean = (ks @ beta.T[:, :, None])[..., 0].T
    var = torch.exp(2 * log_hyp[d])[:, None] - ((ks @ ik) * ks).sum(-1)
    return mean, var.T


class GPPredictor:
    """Prediction and moment matching of a GP in moment-matching form (a base of the frozen model dataclasses).

    A subclass holds the four tensors as its fields; this class reads them and writes nothing but the
    cached :attr:`pair_weights`.

    Attributes:
        log_hyp: ``(D + 2, E)`` log lengthscales, log signal std, log noise std.
        support: ``(M, D)`` points the predictor is expanded on (training or inducing inputs).
        beta: ``(M, E)``; iK: ``(E, M, M)`` (``(K + sn^2 I)^{-1}`` or its sparse analogue).
    """

    log_hyp: Tensor
    support: Tensor
    beta: Tensor
    iK: Tensor

    @property
    def input_dim(self) -> int:
        return int(self.support.shape[1])

    @property
    def output_dim(self) -> int:
        return int(self.beta.shape[1])

    @functools.cached_property
    def pair_weights(self) -> Tensor:
        """``(P, M, M)`` weights of the moment matching's output pairs (fixed with the model, made once)."""
        e = self.output_dim
        return pair_weights(self.beta, self.iK, *torch.triu_indices(e, e))

    def moments(self, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Moment matching at ``x ~ N(m, s)``: ``M`` ``(E,)``, latent ``S`` ``(E, E)``, ``V`` ``(D, E)``."""
        fixed = not (self.beta.requires_grad or self.iK.requires_grad)  # a cached graph would be walked twice
        return moment_match_precomputed(self.support, self.beta, self.iK, self.log_hyp, m, s,
                                        self.pair_weights if fixed else None)

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Posterior mean ``(N, E)`` and latent variance ``(N, E)`` at points ``x`` ``(N, D)``."""
        return predict_on_support(x, self.support, self.beta, self.iK, self.log_hyp)


__all__ = ["DynamicsModel", "GPPredictor", "check_float64", "predict_on_support"]
