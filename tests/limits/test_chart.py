"""``armtrack.limits.chart``: the centred 3-D charts ("rotvec", "vector") the quaternion field lives in."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from armtrack.limits.chart import CHARTS, Chart
from armtrack.limits.rotations import (
    axis_angle_to_quaternion,
    canonical_quaternion,
    geodesic_angle,
    quaternion_multiply,
    random_quaternion,
)

F64 = torch.float64


def assert_close(actual: torch.Tensor, expected: torch.Tensor, atol: float, what: str) -> None:
    """Fail with the worst absolute difference and the index where it occurred."""
    actual, expected = torch.broadcast_tensors(actual.to(F64), expected.to(F64))
    diff = (actual - expected).abs()
    worst = float(diff.max()) if diff.numel() else 0.0
    if not worst <= atol:
        idx = tuple(int(i) for i in np.unravel_index(int(diff.argmax()), tuple(diff.shape)))
        raise AssertionError(f"{what}: worst |difference| {worst:.3g} > {atol:.3g} at index {idx}")


def close_up_to_sign(a: torch.Tensor, b: torch.Tensor, atol: float, what: str) -> None:
    d = torch.minimum((a - b).abs().amax(-1), (a + b).abs().amax(-1))
    assert_close(d, torch.zeros_like(d), atol, what)


@st.composite
def charts(draw: st.DrawFn) -> Chart:
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    return Chart(draw(st.sampled_from(CHARTS)), random_quaternion(generator=g, dtype=F64))


@st.composite
def clouds(draw: st.DrawFn, n: int = 16) -> tuple[Chart, torch.Tensor]:
    """A chart and unit quaternions (mixed signs) within ~170° of its centre."""
    chart = draw(charts())
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    rv = torch.randn(n, 3, generator=g, dtype=F64)
    rv = (
        rv
        / rv.norm(dim=-1, keepdim=True)
        * torch.rand(n, 1, generator=g, dtype=F64)
        * math.radians(170)
    )
    rv[0] = 0.0
    q = quaternion_multiply(chart.centre, axis_angle_to_quaternion(rv))
    signs = torch.where(torch.rand(n, 1, generator=g, dtype=F64) < 0.5, -1.0, 1.0).to(F64)
    return chart, q * signs


@given(cloud=clouds())
def test_round_trip_quaternion_chart_quaternion(cloud: tuple[Chart, torch.Tensor]) -> None:
    chart, q = cloud
    x = chart.to_chart(q)
    assert x.shape == (q.shape[0], 3)
    assert bool((x.norm(dim=-1) <= chart.radius + 1e-12).all()), "inside the chart's ball"
    back = chart.from_chart(x)
    close_up_to_sign(back, q, 1e-10, f"{chart.kind}: from_chart(to_chart(q)) == ±q")
    assert bool((back[:, 0] >= 0).all()), "canonical sign"


@given(chart=charts(), seed=st.integers(0, 10_000))
def test_round_trip_chart_quaternion_chart(chart: Chart, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(32, 3, generator=g, dtype=F64)
    x = (
        x
        / x.norm(dim=-1, keepdim=True)
        * torch.rand(32, 1, generator=g, dtype=F64)
        * 0.95
        * chart.radius
    )
    assert_close(
        chart.to_chart(chart.from_chart(x)), x, 1e-9, f"{chart.kind}: to_chart(from_chart(x)) == x"
    )


@given(cloud=clouds())
def test_double_cover_to_chart_is_even(cloud: tuple[Chart, torch.Tensor]) -> None:
    chart, q = cloud
    assert_close(
        chart.to_chart(-q), chart.to_chart(q), 0.0, f"{chart.kind}: to_chart(−q) == to_chart(q)"
    )
    flipped = Chart(chart.kind, -chart.centre)
    assert_close(flipped.to_chart(q), chart.to_chart(q), 1e-12, "the centre's sign does not matter")


@given(chart=charts())
def test_centre_maps_to_zero(chart: Chart) -> None:
    for c in (chart.centre, -chart.centre):
        assert_close(
            chart.to_chart(c), torch.zeros(3, dtype=F64), 1e-15, f"{chart.kind}: centre ↦ 0"
        )
    close_up_to_sign(chart.from_chart(torch.zeros(3, dtype=F64)), chart.centre, 1e-15, "0 ↦ centre")


@given(cloud=clouds())
def test_chart_norm_is_the_angle_from_the_centre(cloud: tuple[Chart, torch.Tensor]) -> None:
    """rotvec: |x| = θ; vector: |x| = sin(θ/2), θ the geodesic angle from the centre."""
    chart, q = cloud
    theta = geodesic_angle(chart.centre, q)
    r = chart.to_chart(q).norm(dim=-1)
    expected = theta if chart.kind == "rotvec" else torch.sin(theta / 2)
    assert_close(r, expected, 1e-9, f"{chart.kind}: |x| vs θ")


@given(cloud=clouds())
def test_angle_scale(cloud: tuple[Chart, torch.Tensor]) -> None:
    """Radians per chart unit along the radius: 1 for rotvec; a central difference for vector."""
    chart, q = cloud
    x = chart.to_chart(q)
    scale = chart.angle_scale(x)
    assert scale.shape == x.shape[:-1]
    if chart.kind == "rotvec":
        assert_close(scale, torch.ones(1, dtype=F64), 0.0, "rotvec angle_scale == 1")
    keep = (x.norm(dim=-1) > 1e-3) & (x.norm(dim=-1) < 0.97 * chart.radius)
    x = x[keep]
    u = x / x.norm(dim=-1, keepdim=True)
    h = 1e-6
    up, down = chart.from_chart(x + h * u), chart.from_chart(x - h * u)
    fd = geodesic_angle(chart.centre, up) - geodesic_angle(chart.centre, down)
    assert_close(
        chart.angle_scale(x), fd / (2 * h), 1e-5, f"{chart.kind}: angle_scale vs finite difference"
    )


def test_vector_chart_outside_ball_is_pulled_back() -> None:
    chart = Chart("vector", torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=F64))
    q = chart.from_chart(torch.tensor([[0.0, 3.0, 4.0]], dtype=F64))
    assert_close(q, torch.tensor([[0.0, 0.0, 0.6, 0.8]], dtype=F64), 1e-15, "projected to w = 0")


@pytest.mark.parametrize("shape", [(), (5,), (3, 4, 5)], ids=["scalar", "5", "3x4x5"])
@pytest.mark.parametrize("kind", CHARTS)
def test_shapes_and_dtypes(kind: str, shape: tuple[int, ...], dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(0)
    chart = Chart(kind, random_quaternion(generator=g, dtype=F64))  # type: ignore[arg-type]
    q = random_quaternion(*shape, generator=g, dtype=dtype)
    x = chart.to_chart(q)
    assert x.shape == (*shape, 3) and x.dtype == dtype
    back = chart.from_chart(x)
    assert back.shape == (*shape, 4) and back.dtype == dtype
    assert chart.angle_scale(x).shape == shape
    assert chart.relative(q).shape == (*shape, 4)
    assert_close(
        chart.relative(q)[..., 0].clamp(max=0.0), torch.zeros(1), 0.0, "relative has w >= 0"
    )
    # vector chart near w = 0: w = sqrt(1 − |x|²) keeps only ~sqrt(eps) digits
    close_up_to_sign(back, q, 1e-3 if dtype == torch.float32 else 1e-7, "round trip")


def test_kind_is_validated_and_serialised() -> None:
    with pytest.raises(
        ValueError, match=r"chart kind: expected one of \('rotvec', 'vector'\), got 'logmap'"
    ):
        Chart("logmap", torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=F64))  # type: ignore[arg-type]
    c = Chart("rotvec", torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=F64))
    assert c.radius == pytest.approx(math.pi) and Chart("vector", c.centre).radius == 1.0
    assert c.to_dict() == {"kind": "rotvec", "centre_wxyz": [1.0, 0.0, 0.0, 0.0]}
    assert canonical_quaternion(c.centre).tolist() == c.centre.tolist()
