"""The fused, unchecked fast path of the field and the penalty against the plain reference maths.

The reference is written here from the definitions (activations ``k (1 − |x − c_i|² / e_i²)``,
``torch.logsumexp``, :meth:`armtrack.limits.chart.Chart.to_chart`), so a wrong fused product, a wrong
gradient or a wrong cached chart matrix fails these tests.
"""

from __future__ import annotations

import math

import pytest
import torch

from armtrack.limits import JointLimitModel, random_quaternion
from armtrack.limits.chart import Chart
from armtrack.limits.field import FAST_CHUNK as _FAST_CHUNK
from armtrack.limits.field import BlobField, blob_level, blob_level_and_grad


@pytest.fixture(scope="module")
def model(fast_model: JointLimitModel) -> JointLimitModel:
    return fast_model


@pytest.fixture(scope="module")
def field() -> BlobField:
    g = torch.Generator().manual_seed(3)
    c = (torch.rand(40, 3, generator=g, dtype=torch.float64) - 0.5) * 2.0
    e = 0.2 + 0.4 * torch.rand(40, generator=g, dtype=torch.float64)
    return BlobField(c, e, 5.0, 1.3)


def _reference_level(x: torch.Tensor, f: BlobField) -> torch.Tensor:
    d2 = ((x[..., None, :] - f.centres) ** 2).sum(-1)
    a = f.stickiness * (1.0 - d2 / f.radii**2)
    return torch.logsumexp(a, dim=-1) - math.log(f.iso)


def _worst(a: torch.Tensor, b: torch.Tensor) -> str:
    d = (a - b).abs().reshape(-1)
    i = int(torch.argmax(d))
    return f"worst difference {float(d[i]):.3g} at flat index {i}"


@pytest.mark.parametrize("n", [1, 7, _FAST_CHUNK, 3 * _FAST_CHUNK + 5])
def test_fused_level_and_gradient_match_reference(field: BlobField, n: int) -> None:
    """Single-block and multi-block batches, far points included (|x| up to 6 chart units)."""
    x = torch.rand(n, 3, generator=torch.Generator().manual_seed(n), dtype=torch.float64) - 0.5
    x = x * 12.0
    ref = _reference_level(x, field)
    got = field.level(x)
    assert torch.allclose(got, ref, rtol=1e-12, atol=1e-9), _worst(got, ref)
    xr = x.clone().requires_grad_(True)
    _reference_level(xr, field).sum().backward()
    g, grad = field.level_and_grad(x)
    assert torch.allclose(g, ref, rtol=1e-12, atol=1e-9), _worst(g, ref)
    assert torch.allclose(grad, xr.grad, rtol=1e-9, atol=1e-9), _worst(grad, xr.grad)
    g2, grad2 = blob_level_and_grad(x, field.centres, field.radii, field.stickiness, field.iso)
    assert torch.equal(g2, g) and torch.equal(grad2, grad)


def test_fused_level_gradcheck_reverse_and_forward(field: BlobField) -> None:
    x = torch.rand(9, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64) - 0.5
    x = (2.5 * x).requires_grad_(True)
    assert torch.autograd.gradcheck(field.level, (x,), check_forward_ad=True)


def test_blob_level_keeps_gradients_for_centres_and_radii(field: BlobField) -> None:
    """Fitting differentiates the level with respect to the primitives: the general path."""
    x = torch.rand(6, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64) - 0.5
    c = field.centres[:5].clone().requires_grad_(True)
    e = field.radii[:5].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda c, e: blob_level(x, c, e, 5.0, 1.3), (c, e))


def test_float32_fast_path_close_to_float64(model: JointLimitModel) -> None:
    q = random_quaternion(3000, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    p64 = model.penalty(q, check=False)
    p32 = model.penalty(q.float(), check=False)
    assert p32.dtype == torch.float32
    assert torch.allclose(p32.double(), p64, rtol=1e-3, atol=1e-4), _worst(p32.double(), p64)


@pytest.mark.parametrize("shape", [(), (5,), (3, 4, 5)])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_unchecked_penalty_equals_checked(
    model: JointLimitModel, shape: tuple[int, ...], sign: float
) -> None:
    """``check=False`` gives the checked answers (double cover included), any batch shape."""
    n = math.prod(shape)
    q = random_quaternion(n, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    q = (sign * q).reshape(*shape, 4)
    ref = model.penalty(q)
    for got in (model.penalty(q, check=False), model.penalty_residual(q, check=False) ** 2):
        assert got.shape == shape
        assert torch.allclose(got, ref, rtol=1e-12, atol=1e-14), _worst(got, ref)
    lv = model.level(q, check=False)
    assert torch.allclose(lv, model.level(q), rtol=1e-12, atol=1e-12)
    u = model.penalty_residual(q, check=False, signed=True)
    assert torch.allclose(u, -model.level(q) / model.boundary_scale, rtol=1e-12, atol=1e-12)
    assert torch.allclose(torch.relu(u) ** 2, ref, rtol=1e-12, atol=1e-14)


def test_fast_chart_equals_chart_map(model: JointLimitModel) -> None:
    """The cached-matrix chart map equals :meth:`Chart.to_chart`, both charts, near the centre."""
    g = torch.Generator().manual_seed(6)
    q = random_quaternion(2000, generator=g, dtype=torch.float64)
    near = model.chart.centre + 1e-9 * torch.randn(50, 4, generator=g, dtype=torch.float64)
    q = torch.cat((q, near / near.norm(dim=-1, keepdim=True), model.chart.centre[None]))
    for kind in ("rotvec", "vector"):
        m = JointLimitModel(model.blobs, Chart(kind, model.chart.centre), boundary_scale=1.0)
        ref = m.chart.to_chart(q)
        for s in (1.0, -1.0):
            got = m._chart_like(s * q).to_chart(s * q)
            assert torch.allclose(got, ref, rtol=1e-12, atol=1e-12), f"{kind}: {_worst(got, ref)}"


def test_unchecked_penalty_gradcheck_reverse_and_forward(model: JointLimitModel) -> None:
    q = random_quaternion(40, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    q = q[model.penalty(q) > 1e-3][:8].clone().requires_grad_(True)
    assert q.shape[0] >= 4, "the fixture model has too few outside probes"
    assert torch.autograd.gradcheck(
        lambda x: model.penalty(x, check=False), (q,), check_forward_ad=True
    )
    # and the same gradient as the checked path
    a = q.detach().clone().requires_grad_(True)
    b = q.detach().clone().requires_grad_(True)
    model.penalty(a).sum().backward()
    model.penalty(b, check=False).sum().backward()
    assert torch.allclose(a.grad, b.grad, rtol=1e-12, atol=1e-14), _worst(a.grad, b.grad)


def test_unchecked_path_does_not_validate(model: JointLimitModel) -> None:
    """The switch really switches: a non-unit quaternion is refused only by the checked path."""
    q = torch.tensor([[2.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="unit quaternions"):
        model.penalty(q)
    assert model.penalty(q, check=False).shape == (1,)


def test_one_tensor_cache_entry_per_dtype_and_device(model: JointLimitModel) -> None:
    """The model's tensors are built once per (dtype, device) and then reused."""
    fresh = JointLimitModel.from_dict(model.to_dict())
    q = random_quaternion(20, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    for qq in (q, q.float(), q, q.float()):
        fresh.penalty(qq, check=False)
        fresh.contains(qq)
        fresh.project(qq)
    cpu = torch.device("cpu")
    assert sorted(fresh._tensors.built(), key=str) == [(torch.float32, cpu), (torch.float64, cpu)]
    on = fresh._on(q)
    assert fresh._on(q.clone()) is on and on.tables is on.tables
    assert (
        on.field.centres.dtype == torch.float64
        and fresh._on(q.float()).chart.centre.dtype == torch.float32
    )
