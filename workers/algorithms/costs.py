"""Saturating and quadratic costs on a linear map of the trig-augmented state, and the cart-pole cost.

Place in the learning loop: ``pilco.rollout_prediction`` sums ``cost.expected``
over the predicted state Gaussians to get the policy objective ``J``; the
simulation worker or the learner may call ``cost(x)`` on real states to report
the incurred cost with exactly the same definition.

The cost acts on ``z = [r, trig(r)]`` (``features.trig_augment``, length
``R + 2A``) of ``r = T x``, a linear map of the state (``T`` defaults to the identity, ``r = x``):
``y = A z``, ``c(x) = 1 - exp(-(y - target)^T W (y - target) / (2 width^2))``.
The map ``T`` lets the cost see sums of angles, e.g. the two-link arm's ``q1 + q2``, whose sine and
cosine place the hand. Its expectation under ``x ~ N(m, s)``: ``r ~ N(T m, T s T^T)`` exactly, the
exact mean and covariance of ``z`` (``features.joint_with_trig``), then ``y = A z`` is treated as
Gaussian with those moments (moment matching) in the closed form of
``moment_match.expected_saturating_cost``, as in PILCO's loss_cp.m. ``QuadraticCost`` is the same map
without the saturation, ``c(x) = (y - target)^T W (y - target)``, whose expectation is exact in those moments.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, cast, runtime_checkable

import torch

from workers.algorithms.gp.features import check_gaussian, joint_with_trig, normalise_angle_idx, trig_augment
from workers.algorithms.gp.gaussian_moments import expected_saturating_cost

Tensor = torch.Tensor
DTYPE = torch.float64


def _check_maps(cost: SaturatingCost | QuadraticCost) -> None:
    """Validate a cost's maps, target and weight and store them as float64 tensors (``W`` symmetrised)."""
    rdim = cost.state_dim
    if cost.state_map is not None:
        t = torch.as_tensor(cost.state_map, dtype=DTYPE)
        if t.dim() != 2 or t.shape[1] != cost.state_dim or t.shape[0] < 1:
            raise ValueError(f"state_map must be (R, {cost.state_dim}) for S={cost.state_dim}, got {tuple(t.shape)}")
        object.__setattr__(cost, "state_map", t)
        rdim = t.shape[0]
    object.__setattr__(cost, "angle_idx", normalise_angle_idx(cost.angle_idx, rdim))
    zdim = rdim + 2 * len(cost.angle_idx)
    a = torch.eye(zdim, dtype=DTYPE) if cost.A is None else torch.as_tensor(cost.A, dtype=DTYPE)
    if a.dim() != 2 or a.shape[1] != zdim:
        raise ValueError(f"A must be (K, {zdim}) for R={rdim} mapped dims and {len(cost.angle_idx)} angles, "
                         f"got {tuple(a.shape)}")
    k = a.shape[0]
    target, w = torch.as_tensor(cost.target, dtype=DTYPE), torch.as_tensor(cost.W, dtype=DTYPE)
    if target.shape != (k,) or w.shape != (k, k):
        raise ValueError(f"target must be ({k},) and W ({k}, {k}), got {tuple(target.shape)} and {tuple(w.shape)}")
    object.__setattr__(cost, "A", a)
    object.__setattr__(cost, "target", target)
    object.__setattr__(cost, "W", 0.5 * (w + w.T))


def _mapped(cost: SaturatingCost | QuadraticCost, x: Tensor) -> Tensor:
    """``y - target`` of ``(S,)`` or ``(N, S)`` states (``y = A z(T x)``)."""
    if x.dim() not in (1, 2) or x.shape[-1] != cost.state_dim:
        raise ValueError(f"state must be ({cost.state_dim},) or (N, {cost.state_dim}), got {tuple(x.shape)}")
    r = x.to(DTYPE) if cost.state_map is None else x.to(DTYPE) @ cost.state_map.T
    assert cost.A is not None
    return trig_augment(r, cost.angle_idx) @ cost.A.T - cost.target


def _joint(cost: SaturatingCost | QuadraticCost, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
    """The joint ``(mz, sz)`` of ``z = [r, trig(r)]``, ``r = T x``, for ``x ~ N(m, s)``."""
    check_gaussian(m, s, cost.state_dim, "state")
    if cost.state_map is not None:
        t = cost.state_map
        m, s = t @ m, t @ s @ t.T
    mz, sz, _ = joint_with_trig(m, s, cost.angle_idx)
    return mz, sz


@dataclass(frozen=True, eq=False)
class SaturatingCost:
    """``c(x) = 1 - exp(-|A z(T x) - target|_W^2 / (2 width^2))``.

    Attributes:
        target: ``(K,)`` target of ``y = A z``.
        W: ``(K, K)`` symmetric PSD weight.
        width: length scale of the saturation (same units as ``y``).
        state_dim: ``S``, the raw state length.
        angle_idx: angle dims of ``r = T x`` whose sin/cos are appended to ``r`` (``z``).
        A: ``(K, R + 2A)`` linear map; ``None`` means identity (``K = R + 2A``).
        state_map: ``T``, ``(R, S)``; ``None`` means identity (``R = S``, no map applied).
    """

    target: Tensor
    W: Tensor
    width: float
    state_dim: int
    angle_idx: tuple[int, ...] = ()
    A: Tensor | None = field(default=None)
    state_map: Tensor | None = field(default=None)

    def __post_init__(self) -> None:
        _check_maps(self)
        if self.width <= 0:
            raise ValueError(f"width must be positive, got {self.width}")

    @property
    def _a(self) -> Tensor:
        assert self.A is not None
        return self.A

    def __call__(self, x: Tensor) -> Tensor:
        """Deterministic cost of state(s) ``x`` ``(S,)`` or ``(N, S)`` → scalar or ``(N,)``."""
        d = _mapped(self, x)
        return 1.0 - torch.exp(-0.5 * ((d @ self.W) * d).sum(-1) / self.width**2)

    def expected(self, m: Tensor, s: Tensor) -> Tensor:
        """``E[c(x)]`` for ``x ~ N(m, s)``, ``m`` ``(S,)``, ``s`` ``(S, S)`` → scalar (the variance is not computed)."""
        return self._expected_z(*_joint(self, m, s))

    @property
    def joint_angles(self) -> tuple[int, ...] | None:
        """The angles of the state's trig joint that :meth:`expected_joint` takes (``None``: it takes none, the
        cost maps the state first)."""
        return self.angle_idx if self.state_map is None else None

    def expected_joint(self, m: Tensor, s: Tensor, mz: Tensor, sz: Tensor) -> Tensor:
        """``E[c(x)]`` from the joint Gaussian ``(mz, sz)`` of ``[x, trig(x)]`` over :attr:`joint_angles` (the
        long-term prediction has it already); ``m``, ``s`` are unused here."""
        return self._expected_z(mz, sz)

    def _expected_z(self, mz: Tensor, sz: Tensor) -> Tensor:
        a = self._a
        out = expected_saturating_cost(a @ mz, a @ sz @ a.T, self.target, self.W / self.width**2)
        assert isinstance(out, Tensor)
        return out

    def moments(self, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and variance of ``c(x)`` for ``x ~ N(m, s)`` (scalars)."""
        mz, sz = _joint(self, m, s)
        a = self._a
        out = expected_saturating_cost(a @ mz, a @ sz @ a.T, self.target, self.W / self.width**2, return_var=True)
        assert isinstance(out, tuple)
        return out


@dataclass(frozen=True, eq=False)
class QuadraticCost:
    """``c(x) = (y - target)^T W (y - target)`` of ``y = A z(T x)``: the maps of :class:`SaturatingCost` without
    the saturation (GP-MPC's cost in the wall experiment of Kamthe & Deisenroth 2018).

    Under ``x ~ N(m, s)`` the joint of ``z`` has its exact mean and covariance, so
    ``E[c] = (m_y - target)^T W (m_y - target) + tr(W S_y)`` (``m_y = A m_z``, ``S_y = A S_z A^T``) is exact, no
    moment matching beyond the state's own Gaussian. Attributes as :class:`SaturatingCost` (no width).
    """

    target: Tensor
    W: Tensor
    state_dim: int
    angle_idx: tuple[int, ...] = ()
    A: Tensor | None = field(default=None)
    state_map: Tensor | None = field(default=None)

    def __post_init__(self) -> None:
        _check_maps(self)

    def __call__(self, x: Tensor) -> Tensor:
        """Deterministic cost of state(s) ``x`` ``(S,)`` or ``(N, S)`` → scalar or ``(N,)``."""
        d = _mapped(self, x)
        return ((d @ self.W) * d).sum(-1)

    def expected(self, m: Tensor, s: Tensor) -> Tensor:
        """``E[c(x)]`` for ``x ~ N(m, s)``, ``m`` ``(S,)``, ``s`` ``(S, S)`` → scalar."""
        return self._expected_z(*_joint(self, m, s))

    @property
    def joint_angles(self) -> tuple[int, ...] | None:
        """See :attr:`SaturatingCost.joint_angles`."""
        return self.angle_idx if self.state_map is None else None

    def expected_joint(self, m: Tensor, s: Tensor, mz: Tensor, sz: Tensor) -> Tensor:
        """``E[c(x)]`` from the joint Gaussian ``(mz, sz)`` of ``[x, trig(x)]`` (see :attr:`joint_angles`)."""
        return self._expected_z(mz, sz)

    def _expected_z(self, mz: Tensor, sz: Tensor) -> Tensor:
        assert self.A is not None
        a = self.A
        d = a @ mz - self.target
        return d @ self.W @ d + (self.W * (a @ sz @ a.T)).sum()


def cartpole_cost(pole_length: float = 0.5, width: float = 0.25, state_dim: int = 4, x_index: int = 0,
                  theta_index: int = 2) -> SaturatingCost:
    """PILCO cart-pole swing-up cost on the pole-tip distance to the upright target.

    State layout ``[x, x_dot, theta, theta_dot]`` (indices configurable), ``theta = 0``
    hanging down, ``theta = pi`` upright. The tip is at ``(x + l sin theta, -l cos theta)``
    relative to the rail at the pivot height and the target tip is ``(0, l)``, so
    ``d^2 = (x + l sin theta)^2 + l^2 (cos theta + 1)^2`` and
    ``c = 1 - exp(-d^2 / (2 width^2))``.

    Args:
        pole_length: ``l`` in metres (pivot to tip).
        width: cost width in metres (PILCO uses 0.25).
        state_dim, x_index, theta_index: state layout.

    Returns:
        A ``SaturatingCost`` with ``angle_idx = (theta_index,)``.
    """
    zdim = state_dim + 2
    a = torch.zeros(2, zdim, dtype=DTYPE)
    a[0, x_index] = 1.0
    a[0, state_dim] = pole_length  # sin(theta) sits at index S of z
    a[1, state_dim + 1] = -pole_length  # cos(theta) at S + 1
    target = torch.tensor([0.0, pole_length], dtype=DTYPE)
    return SaturatingCost(target, torch.eye(2, dtype=DTYPE), width, state_dim, (theta_index,), a)


def arm_reach_cost(link_lengths: tuple[float, float], target: Sequence[float], width: float = 0.25,
                   state_dim: int = 4, q1_index: int = 0, q2_index: int = 1) -> SaturatingCost:
    """Saturating cost on the two-link arm's hand distance to a target.

    The hand sits at ``(l1 cos q1 + l2 cos(q1 + q2), l1 sin q1 + l2 sin(q1 + q2))``: linear in the
    sines and cosines of ``r = T x = (q1, q1 + q2)``, so the cost uses that state map, angles ``(0, 1)``
    of ``r``, ``z = [q1, q12, sin q1, cos q1, sin q12, cos q12]`` and ``y = A z`` the hand position.

    Args:
        link_lengths: ``(l1, l2)`` in metres.
        target: ``(x, y)`` of the hand target in the shoulder frame (m).
        width: cost width in metres.
        state_dim, q1_index, q2_index: state layout (shoulder and elbow angles).

    Returns:
        A ``SaturatingCost`` with a ``(2, S)`` state map.
    """
    l1, l2 = float(link_lengths[0]), float(link_lengths[1])
    t = torch.zeros(2, state_dim, dtype=DTYPE)
    t[0, q1_index] = 1.0
    t[1, q1_index] = 1.0
    t[1, q2_index] = 1.0
    a = torch.zeros(2, 6, dtype=DTYPE)
    a[0, 3], a[0, 5] = l1, l2  # x = l1 cos q1 + l2 cos q12
    a[1, 2], a[1, 4] = l1, l2  # y = l1 sin q1 + l2 sin q12
    goal = torch.as_tensor([float(v) for v in target], dtype=DTYPE)
    if goal.shape != (2,):
        raise ValueError(f"target must be (x, y), got {list(goal.shape)}")
    return SaturatingCost(goal, torch.eye(2, dtype=DTYPE), width, state_dim, (0, 1), a, t)


def quadratic_target_cost(target_state: Sequence[float] | Tensor, weights: Sequence[float] | Tensor,
                          width: float = 1.0) -> SaturatingCost:
    """Saturating cost on the raw state (no angles): ``W = diag(weights)``, target ``target_state``."""
    t = torch.as_tensor(target_state, dtype=DTYPE)
    return SaturatingCost(t, torch.diag(torch.as_tensor(weights, dtype=DTYPE)), width, t.shape[0])


class ExpectedCost(Protocol):
    """What the long-term prediction needs of a cost: ``E[c(x)]`` for ``x ~ N(m, s)`` (a scalar tensor)."""

    def expected(self, m: Tensor, s: Tensor) -> Tensor: ...


@runtime_checkable
class JointCost(ExpectedCost, Protocol):
    """A cost that also takes the state's trig joint the long-term prediction has already computed."""

    @property
    def joint_angles(self) -> tuple[int, ...] | None: ...

    def expected_joint(self, m: Tensor, s: Tensor, mz: Tensor, sz: Tensor) -> Tensor: ...


@dataclass(frozen=True, eq=False)
class ConstraintPenalty:
    """A cost plus a penalty on the probability of breaking a linear state constraint ``a^T x <= b``.

    ``c(x) = base(x) + weight * 1[a^T x > b]``, so under ``x ~ N(m, s)``
    ``E[c] = E[base] + weight * Phi((a^T m - b) / sqrt(a^T s a))``: how PILCO learns to keep away from
    the cart-pole's wall (GP-MPC puts the same constraint into its planner instead). The probability
    is smooth in ``(m, s)`` (a floor on the variance keeps it so for a near-certain state).

    Attributes:
        base: the task cost (``expected(m, s)``, ``__call__(x)``), or a penalised one (one penalty per constraint).
        a: ``(S,)`` constraint row; b: its bound; weight: the penalty for a broken constraint.
    """

    base: SaturatingCost | ConstraintPenalty
    a: Tensor
    b: float
    weight: float = 1.0
    min_var: float = 1e-10

    def __post_init__(self) -> None:
        a = torch.as_tensor(self.a, dtype=DTYPE)
        if a.shape != (self.base.state_dim,) or not bool(torch.isfinite(a).all()) or not bool((a != 0).any()):
            raise ValueError(f"a must be {self.base.state_dim} finite numbers, not all zero, got {a.tolist()}")
        if not (math.isfinite(self.b) and math.isfinite(self.weight) and self.weight >= 0):
            raise ValueError(f"b must be finite and weight finite and >= 0, got b={self.b}, weight={self.weight}")
        object.__setattr__(self, "a", a)

    @property
    def state_dim(self) -> int:
        return self.base.state_dim

    def violation_probability(self, m: Tensor, s: Tensor) -> Tensor:
        """``P(a^T x > b)`` for ``x ~ N(m, s)`` (scalar)."""
        check_gaussian(m, s, self.state_dim, "state")
        var = (self.a @ s @ self.a).clamp_min(self.min_var)
        return 0.5 * torch.erfc(-(self.a @ m - self.b) / torch.sqrt(2.0 * var))

    def __call__(self, x: Tensor) -> Tensor:
        """Deterministic cost of ``(S,)`` or ``(N, S)`` states: the base cost plus the penalty where broken."""
        return self.base(x) + self.weight * (x.to(DTYPE) @ self.a > self.b).to(DTYPE)

    def expected(self, m: Tensor, s: Tensor) -> Tensor:
        """``E[c(x)]`` for ``x ~ N(m, s)`` (scalar)."""
        return self.base.expected(m, s) + self.weight * self.violation_probability(m, s)

    @property
    def joint_angles(self) -> tuple[int, ...] | None:
        """See :attr:`SaturatingCost.joint_angles`."""
        return self.base.joint_angles

    def expected_joint(self, m: Tensor, s: Tensor, mz: Tensor, sz: Tensor) -> Tensor:
        """``E[c(x)]`` with the base cost's part from the state's trig joint ``(mz, sz)``."""
        return self.base.expected_joint(m, s, mz, sz) + self.weight * self.violation_probability(m, s)


@dataclass(frozen=True, eq=False)
class PaddedCost:
    """A cost over the leading ``base_dim`` dims of a longer state (the trailing ``extra`` dims are ignored).

    Attributes:
        base: any cost with ``expected(m, s)`` (and, for ``__call__``, a deterministic ``base(x)``).
        base_dim: the dims ``base`` acts on; extra: the ignored trailing dims.
    """

    base: ExpectedCost
    base_dim: int
    extra: int

    @property
    def state_dim(self) -> int:
        return self.base_dim + self.extra

    def __call__(self, x: Tensor) -> Tensor:
        """Deterministic cost of ``(S,)`` or ``(N, S)`` states (``S = base_dim + extra``)."""
        if x.dim() not in (1, 2) or x.shape[-1] != self.state_dim:
            raise ValueError(f"state must be ({self.state_dim},) or (N, {self.state_dim}), got {tuple(x.shape)}")
        if not callable(self.base):
            raise TypeError(f"{type(self.base).__name__} has no deterministic cost")
        out: Tensor = self.base(x[..., :self.base_dim])
        return out

    def expected(self, m: Tensor, s: Tensor) -> Tensor:
        """``E[c(x)]`` for ``x ~ N(m, s)``: the base cost's at the marginal of the leading ``base_dim`` dims."""
        check_gaussian(m, s, self.state_dim, "state")
        return self.base.expected(m[:self.base_dim], s[:self.base_dim, :self.base_dim])


def pad_state(cost: ExpectedCost, extra: int, state_dim: int | None = None) -> ExpectedCost:
    """Lift a cost over ``S`` states to ``S + extra`` states ``[x, h]`` that it ignores (e.g. a latent ``h``).

    A ``SaturatingCost`` or ``QuadraticCost`` stays one, with ``state_map = [T, 0]`` (``T`` its map, or the
    identity), so GP-MPC's NumPy planner still takes it; any other cost is wrapped in a ``PaddedCost``.

    Args:
        cost: the cost on ``S`` dims; extra: ``>= 0`` trailing dims to ignore (``0``: ``cost`` itself).
        state_dim: ``S``; default ``cost.state_dim`` (needed for a cost without that attribute).

    Returns:
        The lifted cost.
    """
    if extra < 0:
        raise ValueError(f"extra must be >= 0, got {extra}")
    own = getattr(cost, "state_dim", None)
    sdim = own if state_dim is None else state_dim
    if sdim is None or sdim < 1 or (own is not None and own != sdim):
        raise ValueError(f"state_dim must be the cost's S >= 1 (cost says {own}), got {state_dim}")
    if extra == 0:
        return cost
    if type(cost) in (SaturatingCost, QuadraticCost):
        mapped = cast(SaturatingCost | QuadraticCost, cost)
        t = torch.eye(sdim, dtype=DTYPE) if mapped.state_map is None else mapped.state_map
        lifted = torch.cat([t, t.new_zeros(t.shape[0], extra)], 1)
        return dataclasses.replace(mapped, state_dim=sdim + extra, state_map=lifted)
    return PaddedCost(cost, sdim, extra)
