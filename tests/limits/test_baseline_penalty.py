"""Baseline penalties: zero exactly where the model contains q, even in q, float32 and float64,
gradients (reverse and forward mode) that are right, finite at the singular points (the cone's
axis, the Euler gimbal lock) and lead back inside."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.autograd.forward_ad as fwAD
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from armtrack.limits.baselines import EulerBox, NearestNeighbourField, SwingTwistCone
from armtrack.limits.rotations import quaternion_multiply, random_quaternion
from armtrack.limits.synth import SyntheticSubject

MODELS = [EulerBox, SwingTwistCone, NearestNeighbourField]
F64 = torch.float64


@pytest.fixture(scope="module")
def training() -> torch.Tensor:
    return SyntheticSubject().sample_valid(2000, torch.Generator().manual_seed(0))


@pytest.fixture(scope="module")
def fitted(training: torch.Tensor) -> dict[type, object]:
    """Each baseline fitted once on the same samples."""
    return {cls: cls.fit(training) for cls in MODELS}


@pytest.fixture(scope="module", params=MODELS, ids=lambda c: c.__name__)
def model(request: pytest.FixtureRequest, fitted: dict[type, object]):  # type: ignore[no-untyped-def]
    return fitted[request.param]


@st.composite
def quaternion_batches(draw: st.DrawFn) -> torch.Tensor:
    """``(n, 4)`` float64 unit quaternions: uniform ones from a drawn seed, or normalised arrays
    of hypothesis floats (these hit round values: the identity, axes, the gimbal lock)."""
    n = draw(st.integers(1, 32))
    if draw(st.booleans()):
        g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
        return random_quaternion(n, generator=g, dtype=F64)
    a = draw(arrays(np.float64, (n, 4), elements=st.floats(-1.0, 1.0, allow_subnormal=False)))
    a[np.linalg.norm(a, axis=-1) < 1e-3] = (0.0, 0.0, 1.0, 0.0)
    return torch.as_tensor(a / np.linalg.norm(a, axis=-1, keepdims=True))


def _outside(model, n: int, seed: int, min_residual: float = 0.02) -> torch.Tensor:  # type: ignore[no-untyped-def]
    q = random_quaternion(4 * n + 64, generator=torch.Generator().manual_seed(seed), dtype=F64)
    return q[model.penalty_residual(q) > min_residual][:n]


# ------------------------------------------------------------------------------ properties


@given(q=quaternion_batches())
def test_zero_exactly_where_contained(model, q: torch.Tensor) -> None:
    r = model.penalty_residual(q)
    assert r.shape == q.shape[:-1] and r.dtype == F64
    assert bool(torch.isfinite(r).all()) and bool((r >= 0).all())
    inside = model.contains(q)
    bad = (r == 0) != inside
    assert not bool(bad.any()), f"{model.name}: zero ≠ contains at {q[bad][:3].tolist()}"


@given(q=quaternion_batches())
def test_double_cover(model, q: torch.Tensor) -> None:
    torch.testing.assert_close(
        model.penalty_residual(-q), model.penalty_residual(q), atol=1e-12, rtol=0
    )


@given(q=quaternion_batches())
def test_float32_agrees_with_float64(model, q: torch.Tensor) -> None:
    """Away from the Euler gimbal lock, where flexion and rotation split by rounding."""
    r32 = model.penalty_residual(q.float())
    assert r32.dtype == torch.float32
    keep = EulerBox.angles_deg(q)[:, 1].abs() < 89.9 if isinstance(model, EulerBox) else ...
    torch.testing.assert_close(
        r32.double()[keep], model.penalty_residual(q)[keep], atol=2e-4, rtol=0
    )


@pytest.mark.parametrize("shape", [(), (7,), (3, 4, 5)])
def test_shapes_dtype_device(model, shape: tuple[int, ...], dtype: torch.dtype, device) -> None:  # type: ignore[no-untyped-def]
    q = random_quaternion(*shape, generator=torch.Generator().manual_seed(1), dtype=dtype)
    q = q.to(device)
    r = model.penalty_residual(q)
    assert r.shape == shape and r.dtype == dtype and r.device == q.device
    torch.testing.assert_close(model.penalty(q), r**2)
    torch.testing.assert_close(model.penalty_residual(q, check=False), r)


def test_zero_on_the_training_samples(model, training: torch.Tensor) -> None:
    r = model.penalty_residual(training, check=False)
    assert float((r == 0).double().mean()) > 0.95


# ------------------------------------------------------------------------------- gradients


def test_gradcheck_outside(model) -> None:
    """Reverse- and forward-mode gradients equal finite differences at random outside points
    (a kink, where the nearest interval end or sample changes, is almost never this close)."""
    q = _outside(model, 6, seed=2).requires_grad_(True)
    assert len(q) == 6

    def f(x: torch.Tensor) -> torch.Tensor:
        return model.penalty_residual(x, check=False)

    assert torch.autograd.gradcheck(f, (q,), check_forward_ad=True)
    assert torch.autograd.gradcheck(lambda x: model.penalty(x, check=False), (q,))


def test_gradient_step_reduces_the_penalty(model) -> None:
    """A short step against the gradient lowers the penalty at every outside point, and
    Gauss–Newton steps on the residual (what the tracker's fit takes) reach the inside."""
    q = _outside(model, 64, seed=3).requires_grad_(True)
    p = model.penalty(q)
    (g,) = torch.autograd.grad(p.sum(), q)
    g = g - (g * q).sum(-1, keepdim=True) * q  # tangent to the sphere
    assert bool((torch.linalg.vector_norm(g, dim=-1) > 0).all())
    q0 = q.detach()
    step = 1e-3 * g / torch.linalg.vector_norm(g, dim=-1, keepdim=True)
    q1 = q0 - step
    q1 = q1 / torch.linalg.vector_norm(q1, dim=-1, keepdim=True)
    assert bool((model.penalty(q1) < p.detach()).all())
    x = q0
    for _ in range(25):
        x = x.clone().requires_grad_(True)
        r = model.penalty_residual(x, check=False)
        (j,) = torch.autograd.grad(r.sum(), x)
        j = j - (j * x).sum(-1, keepdim=True) * x
        jn2 = (j * j).sum(-1, keepdim=True).clamp_min(1e-30)
        x = (x - 1.05 * r.detach()[:, None] * j / jn2).detach()
        x = x / torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    assert float(model.contains(x).double().mean()) >= 0.9


def _finite_derivatives(f, q: torch.Tensor) -> None:  # type: ignore[no-untyped-def]
    """Reverse-mode gradient and forward-mode tangents of ``f`` at ``q (n, 4)`` are finite."""
    x = q.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(f(x).sum(), x)
    assert bool(torch.isfinite(g).all()), g
    for k in range(4):
        with fwAD.dual_level():
            t = torch.zeros_like(q)
            t[:, k] = 1.0
            out = fwAD.unpack_dual(f(fwAD.make_dual(q, t)))
            assert out.tangent is not None and bool(torch.isfinite(out.tangent).all())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_cone_smooth_at_its_axis(dtype: torch.dtype) -> None:
    """On the cone's axis (swing exactly 0) and at the swing's antipode (180°): finite
    derivatives; with the twist outside its interval the gradient points back inside."""
    cone = SwingTwistCone((1.0, 0.0, 0.0, 0.0), (30.0, 40.0), (-20.0, 50.0))
    tw = torch.deg2rad(torch.tensor([0.0, 30.0, 90.0, -60.0, 180.0], dtype=F64))
    z = torch.zeros_like(tw)
    axis = torch.stack((torch.cos(tw / 2), torch.sin(tw / 2), z, z), -1).to(dtype)
    antipode = torch.tensor([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.6, 0.8]], dtype=dtype)
    q = torch.cat([axis, antipode])
    r = cone.penalty_residual(q)
    assert r[:2].tolist() == [0.0, 0.0] and bool((r[2:] > 0).all())
    torch.testing.assert_close(r[2], torch.tensor(math.radians(40.0), dtype=dtype))
    _finite_derivatives(cone.penalty_residual, q)
    _finite_derivatives(cone.penalty, q)
    x = axis[2:4].clone().requires_grad_(True)
    (g,) = torch.autograd.grad(cone.penalty(x).sum(), x)
    assert bool((torch.linalg.vector_norm(g, dim=-1) > 0).all())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_euler_box_finite_at_the_gimbal_lock(
    fitted: dict[type, object], dtype: torch.dtype
) -> None:
    """At ±90° ab/adduction (where flexion and rotation are not separable) the box's penalty
    has finite derivatives, and it agrees with ``contains``."""
    model = fitted[EulerBox]
    ang = torch.tensor(
        [[0.0, 90.0, 0.0], [30.0, -90.0, 10.0], [-120.0, 90.0, 170.0], [45.0, -90.0, -45.0]],
        dtype=F64,
    )
    q = EulerBox.from_angles_deg(ang)
    s = math.sqrt(0.5)  # and exactly Rx(±90°) ⊗ rest
    rest = EulerBox.from_angles_deg(torch.zeros(3, dtype=F64))
    exact = quaternion_multiply(
        torch.tensor([[s, s, 0.0, 0.0], [s, -s, 0.0, 0.0]], dtype=F64), rest
    )
    q = torch.cat([q, exact]).to(dtype)
    r = model.penalty_residual(q)
    assert bool(torch.isfinite(r).all())
    if dtype == torch.float64:
        assert torch.equal(r == 0, model.contains(q))
    _finite_derivatives(model.penalty_residual, q)
    _finite_derivatives(model.penalty, q)


def test_nearest_neighbour_kdtree_sees_a_detached_copy(fitted: dict[type, object]) -> None:
    """The field's penalty takes inputs that need grad and tangents (the tree gets a copy)."""
    model = fitted[NearestNeighbourField]
    q = _outside(model, 8, seed=4)
    _finite_derivatives(model.penalty_residual, q)


# ---------------------------------------------------------------------------------- checks


def test_check_rejects_bad_input(model) -> None:
    q = random_quaternion(5, generator=torch.Generator().manual_seed(5), dtype=F64)
    with pytest.raises(ValueError, match="unit quaternions"):
        model.penalty_residual(2.0 * q)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        model.penalty_residual(q[:, :3])
    with pytest.raises(ValueError, match="finite"):
        model.penalty(torch.full((2, 4), float("nan"), dtype=F64))
    with pytest.raises(TypeError, match="float"):
        model.penalty_residual(torch.ones(2, 4, dtype=torch.int64))
    torch.testing.assert_close(
        model.penalty_residual(q.numpy()), model.penalty_residual(q, check=False)
    )
