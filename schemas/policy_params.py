"""The parameters of a PILCO policy as a trial spec ships them (step 5 of the loop to step 6).

The learner optimises an RBF network or a linear controller (``workers/algorithms/pilco/policies.py``) and
sends it in a :class:`~schemas.specs.PilcoPolicySpec` as one of these models; the sim worker rebuilds the
very same policy from it. :data:`PilcoParams` is the union of :class:`RBFPolicyParams` and
:class:`LinearPolicyParams`, discriminated on ``type``. Every number is finite (the base model refuses
``NaN``/``Infinity``) and within ``+-MAX_PARAM`` (1e6, :mod:`schemas.magnitudes`), and every array has the
shape its dimensions imply, with ``S = state_dim``,
``Dp = S + len(angle_idx)`` (the policy input: the non-angle states and the sine and cosine of each
angle), ``U = len(u_max)`` and ``N`` basis functions::

    {"type": "rbf", "version": 1, "state_dim": S, "angle_idx": [..], "u_max": [U],
     "centres": [[Dp] x N], "targets": [[U] x N], "log_lengthscales": [[U] x Dp],
     "log_signal_std": [U], "log_noise_std": [U]}
    {"type": "linear", "version": 1, "state_dim": S, "angle_idx": [..], "u_max": [U],
     "W": [[Dp] x U], "b": [U]}

This is the JSON the learner has always sent (``Policy.to_dict()``).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from annotated_types import MaxLen
from pydantic import Field, model_validator

from schemas.base import Model
from schemas.magnitudes import check_magnitudes

#: Most state dimensions, basis functions and action dimensions a policy may have (a bound on the spec's size).
MAX_POLICY_DIM = 4096
#: A row along the policy input (``Dp = S + len(angle_idx)``, at most twice ``MAX_POLICY_DIM``) or the actions.
Row = Annotated[list[float], MaxLen(2 * MAX_POLICY_DIM)]


def _check_shape(value: list[Any], shape: tuple[int, ...], name: str) -> None:
    """Refuse ``value`` unless it is a list (of rows) of exactly ``shape``; the message says both shapes."""
    widths = {len(r) for r in value} if len(shape) == 2 else set()
    got = (len(value), *widths) if len(widths) <= 1 else None
    if got != shape:
        raise ValueError(f"{name} must have shape {shape}, got {'ragged rows' if got is None else got}")


class _PolicyHead(Model):
    """What both policy types share: the state they read and the bound of their actions."""

    type: Literal["rbf", "linear"]
    version: Literal[1] = 1
    state_dim: int = Field(ge=1, le=MAX_POLICY_DIM, description="S, the raw state length")
    angle_idx: list[int] = Field(max_length=MAX_POLICY_DIM,
                                 description="angle dimensions of the raw state (unique, in [0, S))")
    u_max: list[float] = Field(min_length=1, max_length=MAX_POLICY_DIM, description="U positive action bounds")

    @property
    def input_dim(self) -> int:
        """``Dp = S + len(angle_idx)``, the length of the policy input."""
        return self.state_dim + len(self.angle_idx)

    @property
    def action_dim(self) -> int:
        """``U``."""
        return len(self.u_max)

    def _check_head(self) -> None:
        if len(set(self.angle_idx)) != len(self.angle_idx):
            raise ValueError(f"angle_idx must be unique, got {self.angle_idx}")
        if any(not 0 <= a < self.state_dim for a in self.angle_idx):
            raise ValueError(f"angle_idx entries must lie in [0, {self.state_dim}), got {self.angle_idx}")
        if any(u <= 0 for u in self.u_max):
            raise ValueError(f"u_max must be positive, got {self.u_max}")
        check_magnitudes(self.u_max, "u_max")


class RBFPolicyParams(_PolicyHead):
    """An RBF network policy behind the sine squash (pilco-matlab's ``conCat(@congp, @gSat)``)."""

    type: Literal["rbf"] = "rbf"
    centres: list[Row] = Field(min_length=1, max_length=MAX_POLICY_DIM, description="N x Dp basis centres")
    targets: list[Row] = Field(max_length=MAX_POLICY_DIM, description="N x U training targets of the network")
    log_lengthscales: list[Row] = Field(max_length=2 * MAX_POLICY_DIM, description="Dp x U log lengthscales")
    log_signal_std: list[float] = Field(max_length=MAX_POLICY_DIM, description="U log signal standard deviations")
    log_noise_std: list[float] = Field(max_length=MAX_POLICY_DIM, description="U log noise standard deviations")

    @model_validator(mode="after")
    def _shapes(self) -> RBFPolicyParams:
        self._check_head()
        n, dp, u = len(self.centres), self.input_dim, self.action_dim
        _check_shape(self.centres, (n, dp), "centres")
        _check_shape(self.targets, (n, u), "targets")
        _check_shape(self.log_lengthscales, (dp, u), "log_lengthscales")
        _check_shape(self.log_signal_std, (u,), "log_signal_std")
        _check_shape(self.log_noise_std, (u,), "log_noise_std")
        for name in ("centres", "targets", "log_lengthscales", "log_signal_std", "log_noise_std"):
            check_magnitudes(getattr(self, name), name)
        return self


class LinearPolicyParams(_PolicyHead):
    """An affine controller ``W phi + b`` behind the sine squash (pilco-matlab's ``conlin``)."""

    type: Literal["linear"] = "linear"
    W: list[Row] = Field(max_length=MAX_POLICY_DIM, description="U x Dp gains")
    b: list[float] = Field(max_length=MAX_POLICY_DIM, description="U offsets")

    @model_validator(mode="after")
    def _shapes(self) -> LinearPolicyParams:
        self._check_head()
        _check_shape(self.W, (self.action_dim, self.input_dim), "W")
        _check_shape(self.b, (self.action_dim,), "b")
        check_magnitudes(self.W, "W")
        check_magnitudes(self.b, "b")
        return self


#: A PILCO policy's parameters: RBF network or linear controller, discriminated on ``type``.
PilcoParams = Annotated[RBFPolicyParams | LinearPolicyParams, Field(discriminator="type")]
#: The fields each policy type requires (named when a dict lacks some).
REQUIRED_KEYS = {t: tuple(k for k, f in m.model_fields.items() if f.is_required())
                 for t, m in (("rbf", RBFPolicyParams), ("linear", LinearPolicyParams))}
