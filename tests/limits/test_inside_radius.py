"""The fused quaternion → level pass and the certified inside radius.

The level reference is written from the definitions (:meth:`armtrack.limits.chart.Chart.to_chart`, then
activations ``k (1 − |x − c_i|² / e_i²)`` and ``torch.logsumexp``). The radius is checked for what
it promises: every orientation within it of a pose is inside the model — probed by rotations of
exactly the radius and less, on both sides, both charts, float32 and float64, ``iso ≠ 1``.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from armtrack.limits import JointLimitModel, random_quaternion
from armtrack.limits.chart import Chart
from armtrack.limits.field import FAST_CHUNK as _FAST_CHUNK
from armtrack.limits.field import BlobField
from armtrack.limits.rotations import (
    axis_angle_to_quaternion,
    geodesic_angle,
    quaternion_multiply,
    quaternion_to_matrix,
)
from armtrack.limits.synth import SyntheticSubject


@pytest.fixture(scope="module")
def fitted(fast_model: JointLimitModel) -> JointLimitModel:
    return fast_model


def _variant(m: JointLimitModel, kind: str, iso: float) -> JointLimitModel:
    """The fitted primitives under another chart kind and iso value (a different valid set)."""
    b = m.blobs
    return JointLimitModel(
        BlobField(b.centres, b.radii, b.stickiness, iso),
        Chart(kind, m.chart.centre),
        boundary_scale=m.boundary_scale,
    )


@pytest.fixture(scope="module", params=[("rotvec", 1.0), ("vector", 1.0), ("rotvec", 1.7)])
def model(request: pytest.FixtureRequest, fitted: JointLimitModel) -> JointLimitModel:
    kind, iso = request.param
    if kind == fitted.chart.kind and iso == 1.0:
        return fitted
    return _variant(fitted, kind, iso)


def _reference_level(m: JointLimitModel, q: torch.Tensor) -> torch.Tensor:
    x = m.chart.to_chart(q.double())
    b = m.blobs
    d2 = ((x[..., None, :] - b.centres) ** 2).sum(-1)
    return torch.logsumexp(b.stickiness * (1.0 - d2 / b.radii**2), -1) - math.log(b.iso)


def _probes(m: JointLimitModel, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Uniform orientations, some near the chart's centre and some half a turn from it (w ≈ 0)."""
    g = torch.Generator().manual_seed(11)
    q = random_quaternion(1500, generator=g, dtype=torch.float64)
    c = m.chart.centre
    near = c + 1e-7 * torch.randn(20, 4, generator=g, dtype=torch.float64)
    half = quaternion_multiply(
        c.expand(20, 4),
        axis_angle_to_quaternion(
            (math.pi - 1e-7)
            * torch.nn.functional.normalize(
                torch.randn(20, 3, generator=g, dtype=torch.float64), dim=-1
            )
        ),
    )
    q = torch.cat((q, near / near.norm(dim=-1, keepdim=True), half, c[None]))
    return q.to(dtype)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_fused_level_matches_the_definitions(model: JointLimitModel, sign: float) -> None:
    q = sign * _probes(model)
    ref = _reference_level(model, q)
    got = model.level(q, check=False)  # small, no autograd: the fused pass
    assert torch.allclose(got, ref, rtol=1e-12, atol=1e-10), float((got - ref).abs().max())
    got32 = model.level(q.float(), check=False)
    assert got32.dtype == torch.float32
    assert torch.allclose(got32.double(), ref, rtol=1e-4, atol=2e-3), float(
        (got32.double() - ref).abs().max()
    )


def test_fused_and_general_paths_agree_across_the_chunk_size(model: JointLimitModel) -> None:
    """Batches above the fused pass's size and differentiated ones take the general path."""
    q = random_quaternion(
        _FAST_CHUNK + 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64
    )
    big = model.level(q, check=False)
    small = torch.cat([model.level(q[i : i + 500], check=False) for i in range(0, q.shape[0], 500)])
    assert torch.allclose(big, small, rtol=1e-12, atol=1e-10)
    qr = q[:50].clone().requires_grad_(True)
    lv = model.level(qr, check=False)
    assert lv.requires_grad
    assert torch.allclose(lv.detach(), small[:50], rtol=1e-12, atol=1e-10)


def _rotate_by(
    q: torch.Tensor, angle: torch.Tensor, gen: torch.Generator, left: bool
) -> torch.Tensor:
    axis = torch.nn.functional.normalize(
        torch.randn(q.shape[0], 3, generator=gen, dtype=q.dtype), dim=-1
    )
    d = axis_angle_to_quaternion(axis * angle[:, None])
    return quaternion_multiply(d, q) if left else quaternion_multiply(q, d)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_inside_radius_is_certified(model: JointLimitModel, dtype: torch.dtype) -> None:
    """Every rotation by up to the radius, about any axis, on either side, stays inside."""
    g = torch.Generator().manual_seed(3)
    q = _probes(model, dtype)
    rad = model.inside_radius_rad(q)
    inside = model.contains(q)
    assert rad.dtype == dtype and rad.shape == q.shape[:1]
    assert bool((rad >= 0).all())
    assert not bool((rad[~inside] > 0).any()), "a radius outside the model"
    assert float((rad > 0).sum()) > 0.8 * float(inside.sum()), "certifies most inside poses"
    qs, rs = q[rad > 0], rad[rad > 0]
    shrink = 1.0 - (1e-9 if dtype == torch.float64 else 1e-4)  # rounding of the probe itself
    for trial in range(12):
        frac = torch.ones_like(rs) if trial % 2 else torch.rand(rs.shape, generator=g, dtype=dtype)
        moved = _rotate_by(qs, shrink * frac * rs, g, left=trial % 3 == 0)
        level = model.level(moved.double())
        assert bool((level >= -1e-9).all()), (
            f"{int((level < -1e-9).sum())} probes left the model (worst level {float(level.min()):.3g})"
        )


def test_inside_radius_is_below_the_distance_to_the_boundary(fitted: JointLimitModel) -> None:
    """A lower bound: never more than the angle to the boundary (found by bisection along rays)."""
    q = SyntheticSubject().sample_valid(300, torch.Generator().manual_seed(4))
    q = q[fitted.contains(q)]
    rad = fitted.inside_radius_rad(q)
    g = torch.Generator().manual_seed(5)
    for _ in range(4):  # the boundary along random directions is no nearer than the radius
        axis = torch.nn.functional.normalize(
            torch.randn(q.shape[0], 3, generator=g, dtype=q.dtype), dim=-1
        )
        lo = torch.zeros_like(rad)
        hi = torch.full_like(rad, math.pi)
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            ok = fitted.contains(
                quaternion_multiply(q, axis_angle_to_quaternion(axis * mid[:, None]))
            )
            lo, hi = torch.where(ok, mid, lo), torch.where(ok, hi, mid)
        assert bool((rad <= hi + 1e-9).all())
    assert float(torch.rad2deg(rad).median()) > 1.0, "a useful radius, not just a safe zero"


def test_penalty_residual_returns_the_radius_of_the_same_pass(fitted: JointLimitModel) -> None:
    q = random_quaternion(300, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    for check in (True, False):
        u, rad = fitted.penalty_residual(q, check=check, signed=True, return_inside_radius=True)
        assert torch.allclose(u, fitted.penalty_residual(q, signed=True), rtol=1e-12, atol=1e-12)
        assert torch.allclose(rad, fitted.inside_radius_rad(q), rtol=1e-12, atol=1e-15)
        r, _ = fitted.penalty_residual(q, check=check, return_inside_radius=True)
        assert torch.equal(r, torch.relu(u))
    big = random_quaternion(
        _FAST_CHUNK + 10, generator=torch.Generator().manual_seed(7), dtype=torch.float64
    ).reshape(2, -1, 4)
    u, rad = fitted.penalty_residual(big, check=False, return_inside_radius=True)
    assert u.shape == rad.shape == big.shape[:-1]
    _, rad_m = fitted.penalty_residual(quaternion_to_matrix(big), return_inside_radius=True)
    assert torch.allclose(rad_m, rad, rtol=1e-9, atol=1e-12)  # rotation matrices too (checked)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31 - 1),
    frac=st.floats(0.0, 1.0),
    left=st.booleans(),
)
def test_inside_radius_property(
    fitted: JointLimitModel, seed: int, frac: float, left: bool
) -> None:
    g = torch.Generator().manual_seed(seed)
    q = SyntheticSubject().sample_valid(16, g)
    rad = fitted.inside_radius_rad(q)
    moved = _rotate_by(q, (1.0 - 1e-9) * frac * rad, g, left)
    assert torch.allclose(geodesic_angle(q, moved), (1.0 - 1e-9) * frac * rad, atol=1e-6)
    certified = rad > 0  # (valid poses the model misses have none)
    assert bool((fitted.level(moved[certified]) >= -1e-9).all())
