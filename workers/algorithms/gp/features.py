"""State feature layout shared by the dynamics model, the policies and the cost.

Place in the learning loop: every other module in ``workers.algorithms`` maps a raw
state through the functions here, so the deterministic path (the simulation worker
calling ``policy.act`` on a measured state) and the Gaussian path (long-term
prediction inside ``pilco.policy_search.propagate``) see exactly the same features.

Conventions (all float64):

* Raw state ``x`` has ``S`` entries. ``angle_idx`` lists the angle dimensions.
* Trig block ``trig(x) = [sin x_a1, cos x_a1, sin x_a2, cos x_a2, ...]`` (interleaved,
  in the order of ``angle_idx``), length ``2A`` with ``A = len(angle_idx)``.
* Augmented state ``z = [x, trig(x)]`` has ``S + 2A`` entries (the cost acts on it).
* Policy / model features ``phi(x) = [x_j for j not in angle_idx (ascending), trig(x)]``
  have ``S + A`` entries; ``feature_index`` gives their positions inside ``z``.
  The dynamics GP input is ``[phi(x), u]``.

The Gaussian counterpart ``joint_with_trig`` returns the moment-matched joint of
``z`` when ``x ~ N(m, s)`` (gTrig.m: exact mean/covariance of the trig block and the
exact cross-covariance with ``x``).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch

from workers.algorithms.gp.gaussian_moments import trig_moments

Tensor = torch.Tensor


def normalise_angle_idx(angle_idx: Sequence[int] | Tensor, state_dim: int) -> tuple[int, ...]:
    """Validate angle indices and return them as a tuple of ints.

    Args:
        angle_idx: angle dimensions of the raw state (unique, within ``[0, state_dim)``).
        state_dim: ``S``, length of the raw state.

    Returns:
        The indices as a tuple, in the order given.
    """
    idx = tuple(int(a) for a in (angle_idx.tolist() if isinstance(angle_idx, Tensor) else angle_idx))
    if len(set(idx)) != len(idx):
        raise ValueError(f"angle_idx must be unique, got {list(idx)}")
    for a in idx:
        if not 0 <= a < state_dim:
            raise ValueError(f"angle_idx entries must lie in [0, {state_dim}), got {a}")
    return idx


def non_angle_idx(state_dim: int, angle_idx: Sequence[int]) -> list[int]:
    """Raw-state dimensions that are not angles, ascending."""
    angles = set(angle_idx)
    return [j for j in range(state_dim) if j not in angles]


def feature_index(state_dim: int, angle_idx: Sequence[int]) -> list[int]:
    """Positions of the policy/model features ``phi`` inside ``z = [x, trig(x)]``.

    Args:
        state_dim: ``S``.
        angle_idx: angle dimensions.

    Returns:
        ``S + A`` indices into the augmented vector of length ``S + 2A``.
    """
    return non_angle_idx(state_dim, angle_idx) + list(range(state_dim, state_dim + 2 * len(angle_idx)))


@functools.lru_cache(maxsize=256)
def _index_tensor(idx: tuple[int, ...], device: torch.device) -> Tensor:
    return torch.tensor(idx, dtype=torch.long, device=device)


def take(m: Tensor, s: Tensor, idx: Sequence[int]) -> tuple[Tensor, Tensor]:
    """``m[idx]`` and ``s[idx][:, idx]`` of a Gaussian (the index tensor made once per ``idx``; list indexing
    converts the list on every call, which the long-term prediction's hot path cannot afford)."""
    t = _index_tensor(tuple(idx), m.device)
    return m.index_select(0, t), s.index_select(0, t).index_select(1, t)


def columns(s: Tensor, idx: Sequence[int]) -> Tensor:
    """``s[:, idx]`` with the index tensor made once per ``idx``."""
    return s.index_select(1, _index_tensor(tuple(idx), s.device))


def trig_augment(x: Tensor, angle_idx: Sequence[int]) -> Tensor:
    """Deterministic augmentation ``z = [x, trig(x)]``.

    Args:
        x: state(s), shape ``(S,)`` or ``(N, S)``.
        angle_idx: angle dimensions.

    Returns:
        Shape ``(S + 2A,)`` or ``(N, S + 2A)``.
    """
    if x.dim() not in (1, 2):
        raise ValueError(f"state must have shape (S,) or (N, S), got {tuple(x.shape)}")
    idx = list(angle_idx)
    if not idx:
        return x
    ang = x[..., idx]
    trig = torch.stack([torch.sin(ang), torch.cos(ang)], dim=-1).reshape(*x.shape[:-1], 2 * len(idx))
    return torch.cat([x, trig], dim=-1)


def state_features(x: Tensor, angle_idx: Sequence[int]) -> Tensor:
    """Deterministic policy/model features ``phi(x)``.

    Args:
        x: state(s), shape ``(S,)`` or ``(N, S)``.
        angle_idx: angle dimensions.

    Returns:
        Shape ``(S + A,)`` or ``(N, S + A)``: non-angle dims then interleaved sin/cos.
    """
    z = trig_augment(x, angle_idx)
    return z[..., feature_index(x.shape[-1], angle_idx)]


def check_gaussian(m: Tensor, s: Tensor, dim: int | None = None, name: str = "input") -> None:
    """Raise ``ValueError`` unless ``m`` is ``(d,)`` and ``s`` is ``(d, d)`` (``d == dim`` if given)."""
    if m.dim() != 1:
        raise ValueError(f"{name} mean must be 1-D (d,), got shape {tuple(m.shape)}")
    d = m.shape[0]
    if dim is not None and d != dim:
        raise ValueError(f"{name} mean must have length {dim}, got {d}")
    if s.shape != (d, d):
        raise ValueError(f"{name} covariance must have shape ({d}, {d}), got {tuple(s.shape)}")


def append_gaussian(
    mz: Tensor, sz: Tensor, idx: Sequence[int], mk: Tensor, sk: Tensor, c: Tensor
) -> tuple[Tensor, Tensor]:
    """Append the moments of ``y = g(z_idx)`` to a joint Gaussian over ``z``.

    The cross-covariance is ``cov[z, y] = sz[:, idx] @ c`` where ``c`` is
    ``sz[idx, idx]^{-1} cov[z_idx, y]`` (the PILCO ``C``/``V`` output convention).

    Args:
        mz: joint mean, shape ``(Z,)``.
        sz: joint covariance, shape ``(Z, Z)``.
        idx: indices of the inputs of ``g`` inside ``z``, length ``d``.
        mk: mean of ``y``, shape ``(K,)``.
        sk: covariance of ``y``, shape ``(K, K)``.
        c: ``(d, K)`` input-output matrix.

    Returns:
        ``(m, s)`` of ``[z, y]`` with shapes ``(Z + K,)`` and ``(Z + K, Z + K)``.
    """
    q = columns(sz, idx) @ c
    top = torch.cat([sz, q], dim=1)
    bottom = torch.cat([q.T, sk], dim=1)
    return torch.cat([mz, mk]), torch.cat([top, bottom], dim=0)


def joint_with_trig(m: Tensor, s: Tensor, angle_idx: Sequence[int]) -> tuple[Tensor, Tensor, Tensor]:
    """Moment-matched joint Gaussian of ``z = [x, trig(x)]`` for ``x ~ N(m, s)``.

    Args:
        m: state mean, shape ``(S,)``.
        s: state covariance, shape ``(S, S)``.
        angle_idx: angle dimensions.

    Returns:
        ``(mz, sz, g)``: mean ``(S + 2A,)``, covariance ``(S + 2A, S + 2A)`` and
        ``g`` of shape ``(S, S + A)`` with ``cov[x, phi] = s @ g`` exactly, i.e.
        ``g = s^{-1} cov[x, phi]`` (``g = E[d phi / d x]`` by Stein's lemma, so no
        inverse of ``s`` is needed and ``s`` may be singular).
    """
    check_gaussian(m, s, name="state")
    sdim = m.shape[0]
    idx = list(angle_idx)
    eye = torch.eye(sdim, dtype=m.dtype, device=m.device)
    sel = eye[:, non_angle_idx(sdim, idx)]
    if not idx:
        return m, s, sel
    mt, st, ct = trig_moments(m, s, idx)
    mz, sz = append_gaussian(m, s, list(range(sdim)), mt, st, ct)
    return mz, sz, torch.cat([sel, ct], dim=1)


__all__ = ["append_gaussian", "check_gaussian", "columns", "feature_index", "joint_with_trig", "non_angle_idx",
           "normalise_angle_idx", "state_features", "take", "trig_augment"]
