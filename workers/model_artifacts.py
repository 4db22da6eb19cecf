"""Model artifacts: GP dynamics models and MAP-Elites archives as safetensors bytes (steps 4 and 5 of the loop).

Where it sits: the learner's GP-MPC strategy fits the GP dynamics model and ships it with its proposal
(:func:`model_to_bytes`; the orchestrator stores the bytes like a trial file); the sim worker fetches
them through ``orch/model-data``, checks them against the trial's :class:`~schemas.gpmpc.ModelRef`
(size and sha256) and rebuilds the model with :func:`model_from_bytes`. Nothing is unpickled: the
format is safetensors (named float64 / int64 tensors), bounded in size, and every tensor is checked
(names, dtypes, shapes, finite values) before the model is built; a bad artifact raises
:class:`~schemas.errors.SpecError` with the reason, which fails the trial rather than the worker.

A behaviour map (format 3) travels the same way: the ``map_elites`` strategy keeps its
:class:`~workers.algorithms.qd.archive.Archive` as :func:`archive_to_bytes` (boxes, grid shape and the filled
niches' indices, parameters, descriptors and performance), registered with ``model: {save_as: NAME}``; the
``ite`` strategy reads it back with :func:`archive_from_bytes`, which checks every tensor and rebuilds the
archive (each elite must lie in the niche it names and inside the parameter box).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import safetensors
import safetensors.torch
import torch

from schemas.errors import SpecError
from schemas.gpmpc import MAX_MODEL_BYTES, ModelRef
from workers.algorithms.gp.dynamics import GPDynamics
from workers.algorithms.gp.sparse_dynamics import SparseGPDynamics
from workers.algorithms.qd.archive import MAX_DESCRIPTOR_DIMS, MAX_PARAMS, Archive

#: Versions of the tensor layout, stored in the artifact (``meta_version``): 1 holds one exact or FITC model;
#: 2 a bundle of models (``m<k>.<tensor>``, GP-MPC per robot configuration, or meta-RL's latent-variable GP).
FORMAT_VERSION, BUNDLE_VERSION = 1, 2
#: Version of a MAP-Elites archive artifact (its own layout: ``archive_*`` tensors, see :func:`archive_to_bytes`).
ARCHIVE_VERSION = 3
#: Bounds on what an artifact may describe (training points, inputs, outputs, models, latent dims).
MAX_POINTS, MAX_INPUTS, MAX_OUTPUTS, MAX_MODELS, MAX_LATENT = 50_000, 64, 32, 64, 8
#: ``m<k>.kind`` codes: an exact/FITC :class:`GPDynamics` or a sparse variational :class:`SparseGPDynamics`.
KIND_GP, KIND_SVGP = 0, 1

Dynamics = GPDynamics | SparseGPDynamics


@dataclass(frozen=True, eq=False)
class LatentLayout:
    """Where meta-RL's latent configuration variable ``h`` enters the GP, and what training found.

    Attributes:
        dim: ``L``, the latent dimension; insert_at: the column of the GP input where ``h`` starts (the
            non-angle state dims come first, so ``h`` follows them: the planner's augmented state).
        train_mean, train_var: ``(P, L)`` ``q(h_p)`` of the configurations the model was trained on
            (``None`` when not stored).
    """

    dim: int
    insert_at: int
    train_mean: torch.Tensor | None = None
    train_var: torch.Tensor | None = None


@dataclass(frozen=True, eq=False)
class ModelArtifact:
    """GP dynamics model(s) with the state layout they were trained on.

    Attributes:
        models: One model, or one per robot configuration (``model_index`` of the trial's spec picks).
        state_dim: ``S``, the state length.
        angle_idx: State dimensions that enter the GP as sin/cos.
        latent: The latent layout of a meta-RL model (``None``: no latent inputs).
    """

    models: tuple[Dynamics, ...]
    state_dim: int
    angle_idx: tuple[int, ...]
    latent: LatentLayout | None = None

    @property
    def dynamics(self) -> Dynamics:
        """The first (or only) model."""
        return self.models[0]


def model_to_bytes(dynamics: GPDynamics, state_dim: int, angle_idx: Sequence[int]) -> bytes:
    """The safetensors form of a model: its tensors plus ``meta_version``, ``meta_state_dim``, ``meta_angle_idx``."""
    tensors = dynamics.to_tensors()
    tensors.update(_meta(FORMAT_VERSION, state_dim, angle_idx))
    out: bytes = safetensors.torch.save(tensors)
    return out


def bundle_to_bytes(models: Sequence[Dynamics], state_dim: int, angle_idx: Sequence[int],
                    latent: LatentLayout | None = None) -> bytes:
    """A bundle (format 2): model ``k``'s tensors as ``m<k>.<name>`` with its ``m<k>.kind``, and the latent layout."""
    if not 1 <= len(models) <= MAX_MODELS:
        raise ValueError(f"a bundle holds 1 to {MAX_MODELS} models, got {len(models)}")
    tensors = _meta(BUNDLE_VERSION, state_dim, angle_idx)
    tensors["meta_count"] = torch.tensor([len(models)], dtype=torch.int64)
    for k, dyn in enumerate(models):
        kind = KIND_SVGP if isinstance(dyn, SparseGPDynamics) else KIND_GP
        tensors[f"m{k}.kind"] = torch.tensor([kind], dtype=torch.int64)
        tensors.update({f"m{k}.{name}": t for name, t in dyn.to_tensors().items()})
    if latent is not None:
        tensors["latent_layout"] = torch.tensor([latent.dim, latent.insert_at], dtype=torch.int64)
        if latent.train_mean is not None and latent.train_var is not None:
            tensors["latent_train_mean"] = latent.train_mean.detach().to(torch.float64).contiguous()
            tensors["latent_train_var"] = latent.train_var.detach().to(torch.float64).contiguous()
    out: bytes = safetensors.torch.save(tensors)
    return out


def _meta(version: int, state_dim: int, angle_idx: Sequence[int]) -> dict[str, torch.Tensor]:
    return {"meta_version": torch.tensor([version], dtype=torch.int64),
            "meta_state_dim": torch.tensor([state_dim], dtype=torch.int64),
            "meta_angle_idx": torch.tensor(list(angle_idx), dtype=torch.int64)}


def model_ref(data: bytes, iteration: int) -> ModelRef:
    """The reference a trial spec carries to an artifact made at learn ``iteration``."""
    return ModelRef(iteration=iteration, sha256=hashlib.sha256(data).hexdigest(), size=len(data))


def model_from_bytes(data: bytes, ref: ModelRef | None = None, max_bytes: int = MAX_MODEL_BYTES) -> ModelArtifact:
    """Check and load an artifact (format 1 or 2).

    Args:
        data: The artifact's bytes.
        ref: When given, the bytes must have its size and sha256.
        max_bytes: Refused beyond this size, before parsing.

    Raises:
        SpecError: too large, not the referenced bytes, not safetensors, or tensors that do not make
            a model (names, dtypes, shapes, non-finite values), with the reason.
    """
    tensors = _checked_tensors(data, ref, max_bytes)
    version_t = tensors.get("meta_version")
    if version_t is not None and version_t.dtype == torch.int64 and version_t.shape == (1,) and int(
            version_t[0]) == ARCHIVE_VERSION:
        raise SpecError("model artifact is a MAP-Elites archive (format 3), not a GP model: read it with "
                        "archive_from_bytes")
    meta = {k: tensors.pop(k, None) for k in ("meta_version", "meta_state_dim", "meta_angle_idx")}
    if any(v is None or v.dtype != torch.int64 or v.dim() != 1 for v in meta.values()):
        raise SpecError("model artifact lacks its int64 meta tensors (meta_version, meta_state_dim, meta_angle_idx)")
    version, state_dim = int(meta["meta_version"][0]), int(meta["meta_state_dim"][0])  # type: ignore[index]
    angles = tuple(int(a) for a in meta["meta_angle_idx"].tolist())  # type: ignore[union-attr]
    if version not in (FORMAT_VERSION, BUNDLE_VERSION):
        raise SpecError(f"model artifact format {version} is not supported (expected {FORMAT_VERSION} or "
                        f"{BUNDLE_VERSION})")
    if not 1 <= state_dim <= MAX_INPUTS or len(set(angles)) != len(angles) or any(
            not 0 <= a < state_dim for a in angles):
        raise SpecError(f"model artifact has an invalid state layout: {state_dim} states, angles {list(angles)}")
    for name, t in tensors.items():
        wide = t.dim() == 2 and (t.shape[0] > MAX_POINTS or t.shape[1] > max(MAX_INPUTS, MAX_OUTPUTS) + 2)
        if wide or t.numel() > MAX_POINTS * (MAX_INPUTS + 2):
            raise SpecError(f"model artifact tensor {name} is too large: {tuple(t.shape)}")
    if version == FORMAT_VERSION:
        models: tuple[Dynamics, ...] = (_build(GPDynamics, tensors, ""),)
        latent = None
    else:
        models, latent = _bundle(tensors)
    extra = 0 if latent is None else latent.dim
    d_expected = state_dim + extra + len(angles)  # [non-angle states, h, sin, cos] = S + L + A, then the actions
    for k, dyn in enumerate(models):
        if dyn.output_dim != state_dim or dyn.input_dim <= d_expected:
            raise SpecError(f"model artifact's model {k} predicts {dyn.output_dim} outputs from {dyn.input_dim} "
                            f"inputs; a model of {state_dim} states with {len(angles)} angle(s) and {extra} latent "
                            f"dim(s) predicts {state_dim} from more than {d_expected}")
    if latent is not None and not 0 <= latent.insert_at <= state_dim - len(angles):
        raise SpecError(f"model artifact's latent dims start at input {latent.insert_at}; they must follow the "
                        f"{state_dim - len(angles)} non-angle state dims")
    return ModelArtifact(models, state_dim, angles, latent)


def _checked_tensors(data: bytes, ref: ModelRef | None, max_bytes: int) -> dict[str, torch.Tensor]:
    """The artifact's tensors, after the size bound, the reference (size and sha256) and the safetensors parse."""
    if len(data) > max_bytes:
        raise SpecError(f"model artifact of {len(data)} bytes exceeds the bound of {max_bytes}")
    if ref is not None:
        digest = hashlib.sha256(data).hexdigest()
        if len(data) != ref.size or digest != ref.sha256:
            raise SpecError(f"model artifact is not the one the trial names (size {len(data)} vs {ref.size}, "
                            f"sha256 {digest[:12]}... vs {ref.sha256[:12]}...)")
    try:
        tensors = safetensors.torch.load(bytes(data))
    except (safetensors.SafetensorError, ValueError, RuntimeError) as e:
        raise SpecError(f"model artifact is not a valid safetensors file: {e}") from None
    return dict(tensors)


def _build(cls: type[GPDynamics] | type[SparseGPDynamics], tensors: dict[str, torch.Tensor], prefix: str) -> Dynamics:
    own = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix) and k != f"{prefix}kind"}
    try:
        return cls.from_tensors(own)
    except (ValueError, RuntimeError) as e:  # shapes, dtypes, non-finite values; a singular kernel matrix
        raise SpecError(f"model artifact does not make a GP model{' (' + prefix[:-1] + ')' if prefix else ''}: "
                        f"{e}") from None


def _int_meta(tensors: dict[str, torch.Tensor], name: str, length: int) -> list[int]:
    t = tensors.get(name)
    if t is None or t.dtype != torch.int64 or t.shape != (length,):
        raise SpecError(f"model artifact's {name} must be {length} int64 value(s)")
    return [int(v) for v in t.tolist()]


def _bundle(tensors: dict[str, torch.Tensor]) -> tuple[tuple[Dynamics, ...], LatentLayout | None]:
    (count,) = _int_meta(tensors, "meta_count", 1)
    if not 1 <= count <= MAX_MODELS:
        raise SpecError(f"model artifact holds {count} models; 1 to {MAX_MODELS} are allowed")
    known = {"meta_count", "latent_layout", "latent_train_mean", "latent_train_var"}
    stray = [k for k in tensors if k not in known and not any(k.startswith(f"m{i}.") for i in range(count))]
    if stray:
        raise SpecError(f"model artifact has unknown tensors: {sorted(stray)[:5]}")
    models: list[Dynamics] = []
    for k in range(count):
        (kind,) = _int_meta(tensors, f"m{k}.kind", 1)
        if kind not in (KIND_GP, KIND_SVGP):
            raise SpecError(f"model artifact's model {k} has unknown kind {kind}")
        models.append(_build(GPDynamics if kind == KIND_GP else SparseGPDynamics, tensors, f"m{k}."))
    latent = None
    if "latent_layout" in tensors:
        dim, insert_at = _int_meta(tensors, "latent_layout", 2)
        if not 1 <= dim <= MAX_LATENT:
            raise SpecError(f"model artifact's latent dimension {dim} is outside 1..{MAX_LATENT}")
        mean, var = tensors.get("latent_train_mean"), tensors.get("latent_train_var")
        if (mean is None) != (var is None):
            raise SpecError("model artifact has only one of latent_train_mean and latent_train_var")
        if mean is not None and var is not None:
            ok = (mean.dtype == var.dtype == torch.float64 and mean.dim() == 2 and mean.shape == var.shape
                  and mean.shape[1] == dim and 1 <= mean.shape[0] <= 10_000)
            if not ok or not bool(torch.isfinite(mean).all() and torch.isfinite(var).all() and (var > 0).all()):
                raise SpecError(f"model artifact's latent posteriors must be finite float64 (P, {dim}) means and "
                                "positive variances")
        latent = LatentLayout(dim, insert_at, mean, var)
    return tuple(models), latent


# ------------------------------------------------------------------------------ MAP-Elites archives

_ARCHIVE_TENSORS = ("meta_version", "archive_cells", "archive_box", "archive_param_box", "archive_index",
                    "archive_params", "archive_descriptors", "archive_performance")


def archive_to_bytes(archive: Archive) -> bytes:
    """The safetensors form of an archive (format 3): ``meta_version``, ``archive_cells`` (``d`` int64), the
    ``2 x d`` ``archive_box`` and ``2 x p`` ``archive_param_box``, and the filled niches only: ``archive_index``
    (``m`` int64), ``archive_params`` (``m x p``), ``archive_descriptors`` (``m x d``), ``archive_performance``.
    """
    idx, params, desc, perf = archive.elites()
    tensors = {
        "meta_version": torch.tensor([ARCHIVE_VERSION], dtype=torch.int64),
        "archive_cells": torch.tensor(archive.cells, dtype=torch.int64),
        "archive_box": torch.from_numpy(np.stack([archive.lo, archive.hi])),
        "archive_param_box": torch.from_numpy(np.stack([archive.param_lo, archive.param_hi])),
        "archive_index": torch.from_numpy(idx.astype(np.int64)),
        "archive_params": torch.from_numpy(params),
        "archive_descriptors": torch.from_numpy(desc),
        "archive_performance": torch.from_numpy(perf),
    }
    out: bytes = safetensors.torch.save({k: v.contiguous() for k, v in tensors.items()})
    return out


def archive_from_bytes(data: bytes, ref: ModelRef | None = None, max_bytes: int = MAX_MODEL_BYTES) -> Archive:
    """Check and load an archive artifact (format 3).

    Args:
        data: The artifact's bytes. ref: When given, the bytes must have its size and sha256.
        max_bytes: Refused beyond this size, before parsing.

    Raises:
        SpecError: too large, not the referenced bytes, not safetensors, not format 3, missing or unknown tensors,
            wrong dtypes or shapes, non-finite values, a grid or boxes out of bounds, or elites that do not lie in
            the niches they name or inside the parameter box; with the reason.
    """
    tensors = _checked_tensors(data, ref, max_bytes)
    missing = [k for k in _ARCHIVE_TENSORS if k not in tensors]
    if missing:
        raise SpecError(f"archive artifact lacks tensors {missing}")
    stray = sorted(k for k in tensors if k not in _ARCHIVE_TENSORS)
    if stray:
        raise SpecError(f"archive artifact has unknown tensors: {stray[:5]}")
    t = tensors
    ints = ("meta_version", "archive_cells", "archive_index")
    bad = [k for k in _ARCHIVE_TENSORS if t[k].dtype != (torch.int64 if k in ints else torch.float64)]
    if bad:
        raise SpecError(f"archive artifact tensors {bad} have the wrong dtype (int64 for {list(ints)}, float64 else)")
    if t["meta_version"].shape != (1,) or int(t["meta_version"][0]) != ARCHIVE_VERSION:
        raise SpecError(f"archive artifact format {t['meta_version'].tolist()} is not {ARCHIVE_VERSION}")
    cells, box, pbox = t["archive_cells"], t["archive_box"], t["archive_param_box"]
    if cells.dim() != 1 or not 1 <= cells.shape[0] <= MAX_DESCRIPTOR_DIMS or box.shape != (2, cells.shape[0]):
        raise SpecError(f"archive artifact's grid must be 1..{MAX_DESCRIPTOR_DIMS} cell counts with a (2, d) box; "
                        f"got cells {tuple(cells.shape)}, box {tuple(box.shape)}")
    d = cells.shape[0]
    if pbox.dim() != 2 or pbox.shape[0] != 2 or not 1 <= pbox.shape[1] <= MAX_PARAMS:
        raise SpecError(f"archive artifact's parameter box must be (2, p) with p in 1..{MAX_PARAMS}; got "
                        f"{tuple(pbox.shape)}")
    p = pbox.shape[1]
    idx, params, desc, perf = (t[k] for k in ("archive_index", "archive_params", "archive_descriptors",
                                              "archive_performance"))
    m = idx.shape[0] if idx.dim() == 1 else -1
    if m < 0 or params.shape != (m, p) or desc.shape != (m, d) or perf.shape != (m,):
        raise SpecError(f"archive artifact's elites must be index (m,), params (m, {p}), descriptors (m, {d}) and "
                        f"performance (m,); got {tuple(idx.shape)}, {tuple(params.shape)}, {tuple(desc.shape)}, "
                        f"{tuple(perf.shape)}")
    if not all(bool(torch.isfinite(x).all()) for x in (box, pbox, params, desc, perf)):
        raise SpecError("archive artifact holds non-finite values")
    try:
        archive = Archive(box[0].numpy(), box[1].numpy(), [int(c) for c in cells.tolist()], pbox[0].numpy(),
                          pbox[1].numpy())
        if m > archive.niches:
            raise ValueError(f"{m} elites exceed the grid's {archive.niches} niches")
        archive.restore(idx.numpy(), params.numpy(), desc.numpy(), perf.numpy())
    except ValueError as e:
        raise SpecError(f"archive artifact does not make an archive: {e}") from None
    return archive
