"""A sparse GP in moment-matching form: meta-RL's exported latent-variable GP (steps 4 and 5 of the loop).

:func:`workers.algorithms.lvgp.train_lvgp` exports its sparse variational GP to this form (inducing points,
``beta = Kuu^-1 m``, ``iK = Kuu^-1 - Kuu^-1 S Kuu^-1``, SE-ARD hyperparameters), which the planner's moment
matching (:func:`workers.algorithms.moment_matching.moment_match_precomputed`, the NumPy pass through
``mpc_gp.gp_arrays``) and few-shot inference (:func:`workers.algorithms.lvgp.infer_latent`) consume, and which
a model artifact carries (:mod:`workers.model_artifacts`). Unlike :class:`~workers.algorithms.gp_dynamics.GPDynamics`
it holds no training data, so it cannot be conditioned on new transitions.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

from workers.algorithms.gp_dynamics import check_float64, predict_on_support
from workers.algorithms.moment_matching import moment_match_precomputed
from workers.algorithms.pair_sums import pair_weights

Tensor = torch.Tensor
_NAMES = ("log_hyp", "support", "beta", "iK")


@dataclass(frozen=True, eq=False)
class SparseGPDynamics:
    """A sparse GP in moment-matching form.

    Attributes:
        log_hyp: ``(D + 2, E)`` log lengthscales, log signal std, log noise std.
        support: ``(M, D)`` inducing points; beta: ``(M, E)``; iK: ``(E, M, M)``.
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

    @property
    def sparse(self) -> bool:
        return True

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

    def to_tensors(self) -> dict[str, Tensor]:
        """What a model artifact carries: ``log_hyp``, ``support``, ``beta``, ``iK``."""
        return {k: getattr(self, k).detach().clone().contiguous() for k in _NAMES}

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor]) -> SparseGPDynamics:
        """Rebuild from ``to_tensors`` output, validating names, dtype (float64), shapes and finiteness."""
        if set(tensors) != set(_NAMES):
            raise ValueError(f"model tensors must be exactly {list(_NAMES)}; missing "
                             f"{sorted(set(_NAMES) - set(tensors))}, unknown {sorted(set(tensors) - set(_NAMES))}")
        check_float64(tensors)
        hyp, z, beta, ik = (tensors[k] for k in _NAMES)
        if z.dim() != 2 or z.shape[0] < 1 or z.shape[1] < 1:
            raise ValueError(f"support must be a non-empty (M, D) matrix, got shape {tuple(z.shape)}")
        (m, d), e = z.shape, (beta.shape[1] if beta.dim() == 2 else -1)
        if beta.dim() != 2 or beta.shape[0] != m or e < 1:
            raise ValueError(f"beta must be (M, E) = ({m}, E), got {tuple(beta.shape)}")
        if hyp.shape != (d + 2, e):
            raise ValueError(f"log_hyp must be (D + 2, E) = ({d + 2}, {e}), got {tuple(hyp.shape)}")
        if ik.shape != (e, m, m):
            raise ValueError(f"iK must be (E, M, M) = ({e}, {m}, {m}), got {tuple(ik.shape)}")
        return cls(*(t.detach().clone() for t in (hyp, z, beta, ik)))


__all__ = ["SparseGPDynamics"]
