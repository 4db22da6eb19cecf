"""A sparse GP in moment-matching form: meta-RL's exported latent-variable GP (steps 4 and 5 of the loop).

:func:`workers.algorithms.meta.lvgp.train_lvgp` exports its sparse variational GP to this form (inducing
points, ``beta = Kuu^-1 m``, ``iK = Kuu^-1 - Kuu^-1 S Kuu^-1``, SE-ARD hyperparameters), which the planner's
moment matching (:func:`workers.algorithms.gp.moment_matching.moment_match_precomputed`, the NumPy pass through
``mpc.moment_matching_np.gp_arrays``) and few-shot inference (:func:`workers.algorithms.meta.lvgp.infer_latent`)
consume, and which a model artifact carries (:mod:`workers.model_artifacts`). Prediction and moment matching
are :class:`~workers.algorithms.gp.predictor.GPPredictor`'s, shared with
:class:`~workers.algorithms.gp.dynamics.GPDynamics`; unlike that model it holds no training data, so it cannot
be conditioned on new transitions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from workers.algorithms.gp.predictor import GPPredictor, check_float64

Tensor = torch.Tensor
_NAMES = ("log_hyp", "support", "beta", "iK")


@dataclass(frozen=True, eq=False)
class SparseGPDynamics(GPPredictor):
    """A sparse GP in moment-matching form (``predict``, ``moments``: ``GPPredictor``).

    Attributes:
        log_hyp: ``(D + 2, E)`` log lengthscales, log signal std, log noise std.
        support: ``(M, D)`` inducing points; beta: ``(M, E)``; iK: ``(E, M, M)``.
    """

    log_hyp: Tensor
    support: Tensor
    beta: Tensor
    iK: Tensor

    @property
    def sparse(self) -> bool:
        return True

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
