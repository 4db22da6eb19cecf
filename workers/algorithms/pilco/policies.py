"""PILCO policies: RBF network and linear controller, both behind the sine squash.

Place in the learning loop: the learner optimises a policy with
``policy_search.optimise_policy`` (Gaussian path, ``moments``/``moments_features``), ships
it to the simulation worker as ``to_params()`` (its typed spec form, :mod:`schemas.policy_params`, whose
JSON is ``to_dict()``) and the worker rebuilds it with ``policy_from_params`` and calls ``act(x)`` every
control step (deterministic path).

Both paths start from the raw state ``x`` (length ``S``) and the policy's
``angle_idx``: the policy input is ``phi(x) = [non-angle x, sin/cos of angles]``
(``features.state_features``; Gaussian counterpart ``features.joint_with_trig``),
so ``moments(x, 0)`` equals ``act(x)`` exactly. The pre-squash output ``a(phi)`` is
mapped to ``u = u_max (9 sin a + sin 3a) / 8`` so ``|u| <= u_max``.

Dict format (JSON-friendly, nested float lists)::

    {"type": "rbf", "version": 1, "state_dim": S, "angle_idx": [..], "u_max": [U floats],
     "centres": [[Dp floats] x N], "targets": [[U floats] x N],
     "log_lengthscales": [[U floats] x Dp], "log_signal_std": [U], "log_noise_std": [U]}
    {"type": "linear", "version": 1, "state_dim": S, "angle_idx": [..], "u_max": [U],
     "W": [[Dp floats] x U], "b": [U floats]}

``Dp = S + len(angle_idx)``. The flat vector (``to_flat``/``with_flat``) holds only
the optimised parameters: RBF ``[centres, targets, log_lengthscales]`` and linear
``[W, b]``, each flattened row-major.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import Any

import torch
from pydantic import TypeAdapter

from schemas.policy_params import LinearPolicyParams, PilcoParams, RBFPolicyParams
from workers.algorithms.gp.features import (
    check_gaussian,
    feature_index,
    joint_with_trig,
    normalise_angle_idx,
    state_features,
)
from workers.algorithms.gp.gaussian_moments import squash_moments
from workers.algorithms.gp.moment_matching import gp_precompute, moment_match_mean, se_kernel

Tensor = torch.Tensor
DTYPE = torch.float64


def _t(value: Any, shape: tuple[int, ...], name: str) -> Tensor:
    t = torch.as_tensor(value, dtype=DTYPE)
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    return t


class Policy(abc.ABC):
    """Common squash, feature handling and (de)serialisation.

    Attributes:
        state_dim: ``S``, raw state length.
        angle_idx: angle dimensions of the raw state.
        u_max: ``(U,)`` maximum absolute action per dimension.
    """

    kind = ""

    def __init__(self, state_dim: int, angle_idx: Sequence[int], u_max: Tensor | Sequence[float]) -> None:
        self.state_dim = int(state_dim)
        self.angle_idx = normalise_angle_idx(angle_idx, self.state_dim)
        self.u_max = torch.as_tensor(u_max, dtype=DTYPE).reshape(-1)
        if self.u_max.numel() == 0 or bool((self.u_max <= 0).any()):
            raise ValueError(f"u_max must be a non-empty vector of positive floats, got {self.u_max.tolist()}")

    @property
    def input_dim(self) -> int:
        """``Dp = S + A``, the length of the policy input ``phi``."""
        return self.state_dim + len(self.angle_idx)

    @property
    def action_dim(self) -> int:
        """``U``."""
        return self.u_max.shape[0]

    # --- to be provided by subclasses -------------------------------------------------
    @abc.abstractmethod
    def _pre_act(self, phi: Tensor) -> Tensor:
        """Implemented by each policy type."""

    @abc.abstractmethod
    def _pre_moments(self, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Implemented by each policy type."""

    @abc.abstractmethod
    def to_flat(self) -> Tensor:
        """Optimised parameters as one ``(P,)`` vector."""

    @abc.abstractmethod
    def with_flat(self, theta: Tensor) -> Policy:
        """New policy with parameters from ``theta`` ``(P,)`` (autograd flows to ``theta``)."""

    @abc.abstractmethod
    def _param_dict(self) -> dict[str, Any]:
        """Implemented by each policy type."""

    # --- shared ---------------------------------------------------------------------------
    def _squash(self, a: Tensor) -> Tensor:
        return self.u_max * (9 * torch.sin(a) + torch.sin(3 * a)) / 8

    def act_features(self, phi: Tensor) -> Tensor:
        """Deterministic action from policy inputs ``phi`` ``(Dp,)`` or ``(N, Dp)``."""
        if phi.dim() not in (1, 2) or phi.shape[-1] != self.input_dim:
            raise ValueError(f"policy input must be ({self.input_dim},) or (N, {self.input_dim}), "
                             f"got {tuple(phi.shape)}")
        out = self._squash(self._pre_act(phi.reshape(-1, self.input_dim).to(DTYPE)))
        return out[0] if phi.dim() == 1 else out

    def act(self, x: Tensor) -> Tensor:
        """Deterministic action for a raw state ``x`` ``(S,)`` (or a batch ``(N, S)``) → ``(U,)``/``(N, U)``."""
        if x.dim() not in (1, 2) or x.shape[-1] != self.state_dim:
            raise ValueError(f"state must be ({self.state_dim},) or (N, {self.state_dim}), got {tuple(x.shape)}")
        return self.act_features(state_features(x.to(DTYPE), self.angle_idx))

    def moments_features(self, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Action moments for Gaussian policy inputs ``phi ~ N(m, s)``.

        Args:
            m: ``(Dp,)``; s: ``(Dp, Dp)``.

        Returns:
            ``M`` ``(U,)``, ``S`` ``(U, U)``, ``C = s^{-1} cov[phi, u]`` ``(Dp, U)``.
        """
        check_gaussian(m, s, self.input_dim, "policy input")
        mp, sp, cp = self._pre_moments(m, s)
        mq, sq, cq = squash_moments(mp, sp, list(range(self.action_dim)), self.u_max)
        return mq, sq, cp @ cq

    def moments(self, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Action moments for a Gaussian raw state ``x ~ N(m, s)``.

        Args:
            m: ``(S,)``; s: ``(S, S)``.

        Returns:
            ``M`` ``(U,)``, ``S`` ``(U, U)``, ``C = s^{-1} cov[x, u]`` ``(S, U)``.
        """
        check_gaussian(m, s, self.state_dim, "state")
        mz, sz, g = joint_with_trig(m, s, self.angle_idx)
        f = feature_index(self.state_dim, self.angle_idx)
        mu, su, cu = self.moments_features(mz[f], sz[f][:, f])
        return mu, su, g @ cu

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly description (see module docstring)."""
        head = {"type": self.kind, "version": 1, "state_dim": self.state_dim,
                "angle_idx": list(self.angle_idx), "u_max": self.u_max.tolist()}
        return head | {k: v.detach().tolist() for k, v in self._param_dict().items()}

    def to_params(self) -> RBFPolicyParams | LinearPolicyParams:
        """The typed form a trial spec ships (:mod:`schemas.policy_params`); ``to_dict()`` is its JSON.

        Raises:
            pydantic.ValidationError: a parameter is not finite.
        """
        return _PARAMS.validate_python(self.to_dict())

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Policy:
        """Inverse of ``to_dict`` (dispatches on ``d["type"]``, checks it matches ``cls``)."""
        pol = policy_from_dict(d)
        if not isinstance(pol, cls):
            raise ValueError(f"{cls.__name__}.from_dict got a policy of type {d.get('type')!r}")
        return pol

    @property
    def num_params(self) -> int:
        """``P``, length of the flat parameter vector."""
        return self.to_flat().numel()

    def _check_flat(self, theta: Tensor) -> None:
        if theta.shape != (self.num_params,):
            raise ValueError(f"flat parameters must have shape ({self.num_params},), got {tuple(theta.shape)}")


class RBFPolicy(Policy):
    """Mean of a GP on pseudo-data (gp2.m / congp.m): ``a(phi) = k(phi, centres) beta``.

    ``beta = (K + sn^2 I)^{-1} targets`` per action dim with SE-ARD kernels. The
    signal std (default 1) and noise std (default 0.01) are fixed; centres,
    targets and log lengthscales are optimised.

    Args:
        centres: ``(N, Dp)``; targets: ``(N, U)``; log_lengthscales: ``(Dp, U)``;
        log_signal_std, log_noise_std: ``(U,)``.
    """

    kind = "rbf"

    def __init__(self, state_dim: int, angle_idx: Sequence[int], u_max: Tensor | Sequence[float],
                 centres: Tensor, targets: Tensor, log_lengthscales: Tensor,
                 log_signal_std: Tensor | None = None, log_noise_std: Tensor | None = None) -> None:
        super().__init__(state_dim, angle_idx, u_max)
        dp, u = self.input_dim, self.action_dim
        n = torch.as_tensor(centres).shape[0]
        self.centres = _t(centres, (n, dp), "centres")
        self.targets = _t(targets, (n, u), "targets")
        self.log_lengthscales = _t(log_lengthscales, (dp, u), "log_lengthscales")
        zeros = torch.zeros(u, dtype=DTYPE)
        self.log_signal_std = _t(zeros if log_signal_std is None else log_signal_std, (u,), "log_signal_std")
        self.log_noise_std = _t(zeros + torch.log(torch.tensor(0.01, dtype=DTYPE))
                                if log_noise_std is None else log_noise_std, (u,), "log_noise_std")
        self._beta: Tensor | None = None

    @classmethod
    def initial(cls, m0: Tensor, s0: Tensor, u_max: Tensor | Sequence[float], n_basis: int,
                generator: torch.Generator, angle_idx: Sequence[int] = (),
                lengthscales: Tensor | Sequence[float] | float = 1.0, target_scale: float = 0.1) -> RBFPolicy:
        """PILCO initialisation: centres = ``phi`` of ``n_basis`` draws from ``p(x0) = N(m0, s0)``,
        targets ``~ target_scale * N(0, 1)``, lengthscales given per input dim (or scalar)."""
        check_gaussian(m0, s0, name="initial state")
        sdim = m0.shape[0]
        chol = torch.linalg.cholesky(0.5 * (s0 + s0.T) + 1e-12 * torch.eye(sdim, dtype=DTYPE))
        x = m0 + torch.randn(n_basis, sdim, generator=generator, dtype=DTYPE) @ chol.T
        u = torch.as_tensor(u_max, dtype=DTYPE).reshape(-1).shape[0]
        targets = target_scale * torch.randn(n_basis, u, generator=generator, dtype=DTYPE)
        dp = sdim + len(angle_idx)
        ell = torch.as_tensor(lengthscales, dtype=DTYPE).reshape(-1, 1)
        if n_basis < 1 or ell.shape[0] not in (1, dp):
            raise ValueError(f"need n_basis >= 1 and 1 or {dp} lengthscales, got {n_basis} and {ell.shape[0]}")
        ell = ell.expand(dp, u)
        return cls(sdim, angle_idx, u_max, state_features(x, angle_idx), targets, torch.log(ell).clone())

    @property
    def log_hyp(self) -> Tensor:
        """``(Dp + 2, U)`` in the moment-matching convention."""
        return torch.cat([self.log_lengthscales, self.log_signal_std[None], self.log_noise_std[None]], 0)

    @property
    def beta(self) -> Tensor:
        """``(N, U)`` RBF weights (cached)."""
        if self._beta is None:
            self._beta = gp_precompute(self.centres, self.targets, self.log_hyp)[0]
        return self._beta

    def _pre_act(self, phi: Tensor) -> Tensor:
        return (se_kernel(phi, self.centres, self.log_hyp) @ self.beta.T[:, :, None])[..., 0].T

    def _pre_moments(self, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return moment_match_mean(self.centres, self.beta, self.log_hyp, m, s)

    def to_flat(self) -> Tensor:
        return torch.cat([self.centres.reshape(-1), self.targets.reshape(-1), self.log_lengthscales.reshape(-1)])

    def with_flat(self, theta: Tensor) -> RBFPolicy:
        self._check_flat(theta)
        n, dp, u = self.centres.shape[0], self.input_dim, self.action_dim
        c, t, ll = torch.split(theta, [n * dp, n * u, dp * u])
        return RBFPolicy(self.state_dim, self.angle_idx, self.u_max, c.reshape(n, dp), t.reshape(n, u),
                         ll.reshape(dp, u), self.log_signal_std, self.log_noise_std)

    def _param_dict(self) -> dict[str, Tensor]:
        return {"centres": self.centres, "targets": self.targets, "log_lengthscales": self.log_lengthscales,
                "log_signal_std": self.log_signal_std, "log_noise_std": self.log_noise_std}


class LinearPolicy(Policy):
    """Affine controller ``a(phi) = W phi + b`` (conlin.m) behind the squash.

    Args:
        W: ``(U, Dp)``; b: ``(U,)``.
    """

    kind = "linear"

    def __init__(self, state_dim: int, angle_idx: Sequence[int], u_max: Tensor | Sequence[float],
                 W: Tensor, b: Tensor) -> None:
        super().__init__(state_dim, angle_idx, u_max)
        self.W = _t(W, (self.action_dim, self.input_dim), "W")
        self.b = _t(b, (self.action_dim,), "b")

    @classmethod
    def initial(cls, state_dim: int, u_max: Tensor | Sequence[float], angle_idx: Sequence[int] = (),
                generator: torch.Generator | None = None, scale: float = 0.0) -> LinearPolicy:
        """Zero bias and ``W ~ scale * N(0, 1)`` (zeros when ``scale == 0``; a generator is needed otherwise)."""
        u = torch.as_tensor(u_max, dtype=DTYPE).reshape(-1).shape[0]
        dp = state_dim + len(angle_idx)
        w = torch.zeros(u, dp, dtype=DTYPE)
        if scale != 0.0:
            if generator is None:
                raise ValueError("a torch.Generator is required when scale != 0")
            w = scale * torch.randn(u, dp, generator=generator, dtype=DTYPE)
        return cls(state_dim, angle_idx, u_max, w, torch.zeros(u, dtype=DTYPE))

    def _pre_act(self, phi: Tensor) -> Tensor:
        return phi @ self.W.T + self.b

    def _pre_moments(self, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        cov = self.W @ s @ self.W.T
        return self.W @ m + self.b, 0.5 * (cov + cov.T), self.W.T

    def to_flat(self) -> Tensor:
        return torch.cat([self.W.reshape(-1), self.b])

    def with_flat(self, theta: Tensor) -> LinearPolicy:
        self._check_flat(theta)
        u, dp = self.W.shape
        return LinearPolicy(self.state_dim, self.angle_idx, self.u_max, theta[: u * dp].reshape(u, dp),
                            theta[u * dp:])

    def _param_dict(self) -> dict[str, Tensor]:
        return {"W": self.W, "b": self.b}


_KEYS = {"rbf": ("centres", "targets", "log_lengthscales", "log_signal_std", "log_noise_std"),
         "linear": ("W", "b")}


_PARAMS: TypeAdapter[RBFPolicyParams | LinearPolicyParams] = TypeAdapter(PilcoParams)


def policy_from_params(p: RBFPolicyParams | LinearPolicyParams) -> Policy:
    """Rebuild a policy from its typed spec form (shapes already checked there)."""
    head = (p.state_dim, p.angle_idx, p.u_max)
    if isinstance(p, RBFPolicyParams):
        return RBFPolicy(*head, *(torch.tensor(v, dtype=DTYPE) for v in (
            p.centres, p.targets, p.log_lengthscales, p.log_signal_std, p.log_noise_std)))
    return LinearPolicy(*head, torch.tensor(p.W, dtype=DTYPE), torch.tensor(p.b, dtype=DTYPE))


def policy_from_dict(d: dict[str, Any]) -> Policy:
    """Rebuild a policy from ``Policy.to_dict()`` output; raises ``ValueError`` on malformed input."""
    kind = d.get("type")
    if kind not in _KEYS:
        raise ValueError(f"policy type must be one of {sorted(_KEYS)}, got {kind!r}")
    missing = [k for k in ("state_dim", "angle_idx", "u_max", *_KEYS[kind]) if k not in d]
    if missing:
        raise ValueError(f"policy dict of type {kind!r} lacks keys {missing}")
    head = (int(d["state_dim"]), [int(a) for a in d["angle_idx"]], d["u_max"])
    params = [torch.as_tensor(d[k], dtype=DTYPE) for k in _KEYS[kind]]
    if kind == "rbf":
        return RBFPolicy(*head, *params)
    return LinearPolicy(*head, *params)


__all__ = ["LinearPolicy", "Policy", "RBFPolicy", "policy_from_dict", "policy_from_params"]
