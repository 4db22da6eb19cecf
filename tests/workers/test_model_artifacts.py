"""Model artifacts: a GP model round-trips through safetensors bytes; anything else is refused with a reason."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
import safetensors.torch
import torch

from schemas.errors import SpecError
from workers.algorithms.gp.dynamics import GPDynamics
from workers.algorithms.gp.sparse_dynamics import SparseGPDynamics
from workers.algorithms.qd.archive import Archive
from workers.model_artifacts import (
    MAX_POINTS,
    LatentLayout,
    archive_from_bytes,
    archive_to_bytes,
    bundle_to_bytes,
    model_from_bytes,
    model_ref,
    model_to_bytes,
)

DT = torch.float64


def model(n: int = 12, sparse: bool = False) -> GPDynamics:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n, 6, generator=g, dtype=DT)
    y = torch.randn(n, 4, generator=g, dtype=DT)
    hyp = torch.zeros(8, 4, dtype=DT)
    hyp[7] = -2.0
    return GPDynamics.from_data(x, y, hyp, x[:5].clone() if sparse else None)


@pytest.mark.parametrize("sparse", [False, True])
def test_round_trip_with_the_reference(sparse: bool) -> None:
    dyn = model(sparse=sparse)
    blob = model_to_bytes(dyn, 4, (2,))
    ref = model_ref(blob, 3)
    assert ref.iteration == 3 and ref.size == len(blob) and ref.sha256 == hashlib.sha256(blob).hexdigest()
    art = model_from_bytes(blob, ref)
    assert art.state_dim == 4 and art.angle_idx == (2,) and art.dynamics.sparse == sparse
    probe = torch.randn(3, 6, generator=torch.Generator().manual_seed(1), dtype=DT)
    for a, b in zip(art.dynamics.predict(probe), dyn.predict(probe), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


def tensors_of(blob: bytes) -> dict[str, torch.Tensor]:
    return dict(safetensors.torch.load(blob))


def test_refusals_say_why() -> None:
    blob = model_to_bytes(model(), 4, (2,))
    with pytest.raises(SpecError, match="exceeds the bound"):
        model_from_bytes(blob, max_bytes=len(blob) - 1)
    with pytest.raises(SpecError, match="not the one the trial names"):
        model_from_bytes(blob, model_ref(blob[:-1] + b"\x00", 0))
    with pytest.raises(SpecError, match="not a valid safetensors"):
        model_from_bytes(b"\x00" * 64)
    t = tensors_of(blob)
    t["inputs"][0, 0] = float("nan")
    with pytest.raises(SpecError, match="non-finite"):
        model_from_bytes(safetensors.torch.save(t))
    t = tensors_of(blob)
    t["targets"] = t["targets"].to(torch.float32)
    with pytest.raises(SpecError, match="float64"):
        model_from_bytes(safetensors.torch.save(t))
    t = tensors_of(blob)
    del t["meta_state_dim"]
    with pytest.raises(SpecError, match="meta tensors"):
        model_from_bytes(safetensors.torch.save(t))
    t = tensors_of(blob)
    t["meta_angle_idx"] = torch.tensor([7], dtype=torch.int64)
    with pytest.raises(SpecError, match="invalid state layout"):
        model_from_bytes(safetensors.torch.save(t))
    t = tensors_of(blob)
    t["pickle"] = torch.zeros(1, 1, dtype=DT)  # no tensor the format does not name
    with pytest.raises(SpecError, match="unknown"):
        model_from_bytes(safetensors.torch.save(t))
    t = tensors_of(blob)
    t["inputs"] = torch.zeros(MAX_POINTS + 1, 6, dtype=DT)
    with pytest.raises(SpecError, match="too large"):
        model_from_bytes(safetensors.torch.save(t), max_bytes=1 << 30)


def svgp(d: int = 8, e: int = 4, m: int = 6) -> SparseGPDynamics:
    g = torch.Generator().manual_seed(2)
    a = torch.randn(e, m, m, generator=g, dtype=DT)
    hyp = torch.zeros(d + 2, e, dtype=DT)
    hyp[d + 1] = -2.0
    return SparseGPDynamics(hyp, torch.randn(m, d, generator=g, dtype=DT), torch.randn(m, e, generator=g, dtype=DT),
                            0.01 * (a @ a.transpose(1, 2)))


def test_a_bundle_holds_models_of_both_kinds_and_the_latent_layout() -> None:
    mean, var = torch.tensor([[0.1, -0.2], [0.3, 0.4]], dtype=DT), torch.tensor([[0.5, 0.6], [0.7, 0.8]], dtype=DT)
    blob = bundle_to_bytes([svgp(), svgp(m=3)], 4, (2,), LatentLayout(2, 3, mean, var))
    art = model_from_bytes(blob, model_ref(blob, 1))
    assert [m.support.shape[0] for m in art.models] == [6, 3] and art.dynamics is art.models[0]
    assert all(isinstance(m, SparseGPDynamics) for m in art.models)
    assert art.latent is not None and (art.latent.dim, art.latent.insert_at) == (2, 3)
    assert art.latent.train_mean is not None and torch.equal(art.latent.train_mean, mean)
    probe = torch.randn(3, 8, generator=torch.Generator().manual_seed(1), dtype=DT)
    for a, b in zip(art.models[0].predict(probe), svgp().predict(probe), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    plain = model_from_bytes(bundle_to_bytes([model(), svgp(d=6), model(sparse=True)], 4, (2,)))
    assert [type(m) for m in plain.models] == [GPDynamics, SparseGPDynamics, GPDynamics] and plain.latent is None


def test_bundle_refusals_say_why() -> None:
    blob = bundle_to_bytes([svgp()], 4, (2,), LatentLayout(2, 3))
    t = tensors_of(blob)
    t["m0.kind"] = torch.tensor([7], dtype=torch.int64)
    with pytest.raises(SpecError, match="unknown kind 7"):
        model_from_bytes(safetensors.torch.save(t))
    t = tensors_of(blob)
    t["meta_count"] = torch.tensor([2], dtype=torch.int64)  # names a model the file lacks
    with pytest.raises(SpecError, match=r"m1\.kind"):
        model_from_bytes(safetensors.torch.save(t))
    t = tensors_of(blob)
    t["m1.beta"] = torch.zeros(1, 1, dtype=DT)  # a tensor of no model the file declares
    with pytest.raises(SpecError, match="unknown tensors"):
        model_from_bytes(safetensors.torch.save(t))
    t = tensors_of(blob)
    t["m0.iK"][0, 0, 0] = float("inf")
    with pytest.raises(SpecError, match="non-finite"):
        model_from_bytes(safetensors.torch.save(t))
    t = tensors_of(blob)
    t["latent_layout"] = torch.tensor([2, 4], dtype=torch.int64)  # h must follow the 3 non-angle state dims
    with pytest.raises(SpecError, match="must follow"):
        model_from_bytes(safetensors.torch.save(t))
    with pytest.raises(SpecError, match="latent dim"):  # without the latent layout, 8 inputs do not fit
        model_from_bytes(bundle_to_bytes([svgp(d=6)], 4, (2,), LatentLayout(2, 3)))
    t = tensors_of(bundle_to_bytes([svgp()], 4, (2,), LatentLayout(2, 3, torch.zeros(2, 2, dtype=DT),
                                                                    torch.ones(2, 2, dtype=DT))))
    t["latent_train_var"][0, 0] = -1.0
    with pytest.raises(SpecError, match="positive variances"):
        model_from_bytes(safetensors.torch.save(t))
    with pytest.raises(ValueError, match="1 to 64 models"):
        bundle_to_bytes([], 4, (2,))


# ------------------------------------------------------------------------------ MAP-Elites archives

def archive(filled: int = 30) -> Archive:
    rng = np.random.default_rng(0)
    a = Archive([0.0, 0.0], [1.0, 2.0], [5, 8], [-1.0] * 3, [1.0] * 3)
    a.insert(rng.uniform(-1.0, 1.0, (filled, 3)), rng.uniform(0.0, 1.0, (filled, 2)) * [1.0, 2.0],
             rng.normal(size=filled))
    return a


def test_an_archive_round_trips() -> None:
    a = archive()
    blob = archive_to_bytes(a)
    b = archive_from_bytes(blob, model_ref(blob, 4))
    assert b.cells == a.cells and b.niches == 40 and len(b) == len(a) > 10
    for x, y in ((b.lo, a.lo), (b.hi, a.hi), (b.param_lo, a.param_lo), (b.param_hi, a.param_hi)):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(b.elites(), a.elites(), strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(b.grid(), a.grid())
    assert b.qd_score(-5.0) == a.qd_score(-5.0)
    empty = archive_from_bytes(archive_to_bytes(Archive([0.0], [1.0], 4, [0.0], [1.0])))
    assert len(empty) == 0 and empty.niches == 4
    with pytest.raises(SpecError, match="archive_from_bytes"):  # the GP loader names the archive's reader
        model_from_bytes(blob)
    with pytest.raises(SpecError, match="lacks tensors"):  # and the archive loader refuses a GP model
        archive_from_bytes(model_to_bytes(model(), 4, (2,)))


def test_archive_refusals_say_why() -> None:
    blob = archive_to_bytes(archive())
    with pytest.raises(SpecError, match="exceeds the bound"):
        archive_from_bytes(blob, max_bytes=len(blob) - 1)
    with pytest.raises(SpecError, match="not the one the trial names"):
        archive_from_bytes(blob, model_ref(blob[:-1] + b"\x00", 0))
    with pytest.raises(SpecError, match="not a valid safetensors"):
        archive_from_bytes(b"\x00" * 64)

    def refused(match: str, **change: torch.Tensor) -> None:
        t = tensors_of(blob)
        t.update({k: v.contiguous() for k, v in change.items()})
        with pytest.raises(SpecError, match=match):
            archive_from_bytes(safetensors.torch.save(t))

    t = tensors_of(blob)
    perf, params, desc = t["archive_performance"], t["archive_params"], t["archive_descriptors"]
    refused("non-finite", archive_performance=torch.where(torch.arange(len(perf)) == 2, math.nan, perf))
    refused("non-finite", archive_params=params.clone().fill_(math.inf))
    refused("wrong dtype", archive_params=params.to(torch.float32))
    refused(r"params \(m, 3\)", archive_params=params[:-1])
    refused(r"descriptors \(m, 2\)", archive_descriptors=desc[:, :1])
    refused("format", meta_version=torch.tensor([1], dtype=torch.int64))
    refused("unknown tensors", pickle=torch.zeros(1, dtype=DT))
    refused("1..8 cell counts", archive_cells=torch.ones(9, dtype=torch.int64),
            archive_box=torch.zeros(2, 9, dtype=DT))
    refused("at most 100000", archive_cells=torch.tensor([1000, 1000], dtype=torch.int64))
    refused("lo < hi", archive_box=torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=DT))
    refused("does not fall in the niche", archive_descriptors=desc.flip(0))
    refused("outside the parameter box", archive_params=params * 3.0)
    index = t["archive_index"].clone()
    index[1] = index[0]
    refused("distinct integer niche indices", archive_index=index)
    t = tensors_of(blob)
    del t["archive_index"]
    with pytest.raises(SpecError, match=r"lacks tensors \['archive_index'\]"):
        archive_from_bytes(safetensors.torch.save(t))
