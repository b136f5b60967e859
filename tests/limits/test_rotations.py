"""Property tests for ``armtrack.limits.rotations``: round trips, the double cover, conventions, sampling.

Quaternions are (w, x, y, z), real part first. scipy (``scalar_first=True``) is the independent
reference for the conventions; the paper's eqs. (1–2) are the naive reference for
``matrix_to_quaternion``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from scipy.spatial.transform import Rotation

from armtrack.limits.rotations import (
    axis_angle_to_quaternion,
    canonical_quaternion,
    geodesic_angle,
    matrix_to_quaternion,
    quaternion_angle,
    quaternion_apply,
    quaternion_conjugate,
    quaternion_mean,
    quaternion_multiply,
    quaternion_to_axis_angle,
    quaternion_to_matrix,
    random_quaternion,
    sign_consistent,
    slerp,
)

F64 = torch.float64
SHAPES = [(), (5,), (3, 4, 5)]
SHAPE_IDS = ["scalar", "5", "3x4x5"]
# Singular and near-singular angles: 0, tiny, near π and exactly π.
SPECIAL_ANGLES = [0.0, 1e-7, 1e-3, 1.0, math.pi / 2, math.pi - 1e-3, math.pi - 1e-6, math.pi]


def assert_close(actual: torch.Tensor, expected: torch.Tensor, atol: float, what: str) -> None:
    """Fail with the worst absolute difference and the index where it occurred."""
    actual, expected = torch.broadcast_tensors(actual.to(F64), expected.to(F64))
    diff = (actual - expected).abs()
    if diff.numel() == 0:
        return
    worst = float(diff.max())
    if not worst <= atol:
        idx = np.unravel_index(int(diff.argmax()), tuple(diff.shape)) if diff.ndim else ()
        raise AssertionError(
            f"{what}: worst |difference| {worst:.3g} > {atol:.3g} at index {tuple(int(i) for i in idx)}: "
            f"got {actual[idx].tolist()}, expected {expected[idx].tolist()}"
        )


def close_up_to_sign(a: torch.Tensor, b: torch.Tensor, atol: float, what: str) -> None:
    """Quaternions equal as rotations: ``a == b`` or ``a == -b``, row by row."""
    d = torch.minimum((a - b).abs().amax(-1), (a + b).abs().amax(-1))
    assert_close(d, torch.zeros_like(d), atol, what)


def tol(dtype: torch.dtype) -> float:
    return 1e-5 if dtype == torch.float32 else 1e-12


# ---------------------------------------------------------------- strategies

unit_vectors = st.tuples(*[st.floats(-1.0, 1.0) for _ in range(3)]).filter(
    lambda v: sum(c * c for c in v) > 1e-2
)
angles = st.one_of(st.sampled_from(SPECIAL_ANGLES), st.floats(0.0, math.pi))


@st.composite
def quaternions(draw: st.DrawFn) -> torch.Tensor:
    """Unit quaternions (float64), both signs, including w = 0 and w = ±1."""
    special = draw(st.sampled_from(["random", "w0", "identity"]))
    if special == "w0":
        v = torch.tensor(draw(unit_vectors), dtype=F64)
        q = torch.cat((torch.zeros(1, dtype=F64), v))
    elif special == "identity":
        q = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=F64)
    else:
        c = draw(
            st.tuples(*[st.floats(-1.0, 1.0) for _ in range(4)]).filter(
                lambda v: sum(x * x for x in v) > 1e-2
            )
        )
        q = torch.tensor(c, dtype=F64)
    q = q / q.norm()
    return -q if draw(st.booleans()) else q


@st.composite
def rotvecs(draw: st.DrawFn) -> torch.Tensor:
    """Rotation vectors (float64) with angle in [0, π], singular angles over-represented."""
    axis = torch.tensor(draw(unit_vectors), dtype=F64)
    return axis / axis.norm() * draw(angles)


def paper_matrix_to_quaternion(m: torch.Tensor) -> torch.Tensor:
    """Herda et al. eqs. (1–2), naively: θ from the trace, the axis from M − Mᵀ (float64)."""
    theta = torch.acos(((m.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    skew = torch.stack(
        (m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]),
        dim=-1,
    )
    axis = skew / (2 * torch.sin(theta)).unsqueeze(-1)
    return torch.cat(
        (torch.cos(theta / 2).unsqueeze(-1), torch.sin(theta / 2).unsqueeze(-1) * axis), -1
    )


# ---------------------------------------------------------------- conventions (scipy as reference)


@given(q=quaternions())
def test_convention_quaternion_order(q: torch.Tensor) -> None:
    """(w, x, y, z), real part first: our matrix equals scipy's with ``scalar_first=True``."""
    ours = quaternion_to_matrix(q)
    ref = torch.from_numpy(Rotation.from_quat(q.numpy(), scalar_first=True).as_matrix())
    assert_close(ours, ref, 1e-12, "quaternion_to_matrix vs scipy (scalar_first=True)")


def test_convention_quaternion_order_literal() -> None:
    """A quarter turn about +z is ``(cos 45°, 0, 0, sin 45°)`` and takes +x to +y."""
    q = axis_angle_to_quaternion(torch.tensor([0.0, 0.0, math.pi / 2], dtype=F64))
    s = math.sqrt(0.5)
    assert_close(q, torch.tensor([s, 0.0, 0.0, s], dtype=F64), 1e-15, "quaternion layout")
    assert_close(
        quaternion_apply(q, torch.tensor([1.0, 0.0, 0.0], dtype=F64)),
        torch.tensor([0.0, 1.0, 0.0], dtype=F64),
        1e-15,
        "active rotation of +x",
    )


@given(a=quaternions(), b=quaternions())
def test_convention_hamilton_product_applies_right_first(a: torch.Tensor, b: torch.Tensor) -> None:
    """``a ⊗ b`` is the rotation that applies ``b`` first, then ``a`` (scipy ``ra * rb``)."""
    ab = quaternion_multiply(a, b)
    ref = Rotation.from_quat(a.numpy(), scalar_first=True) * Rotation.from_quat(
        b.numpy(), scalar_first=True
    )
    # The product itself (not only its rotation): scipy composes quaternions without canonicalising.
    assert_close(
        ab,
        torch.from_numpy(ref.as_quat(scalar_first=True, canonical=False)),
        1e-12,
        "Hamilton product vs scipy composition",
    )
    assert_close(
        quaternion_to_matrix(ab),
        quaternion_to_matrix(a) @ quaternion_to_matrix(b),
        1e-12,
        "R(a ⊗ b) == R(a) @ R(b)",
    )
    v = torch.tensor([0.3, -1.2, 2.0], dtype=F64)
    assert_close(
        quaternion_apply(ab, v),
        quaternion_apply(a, quaternion_apply(b, v)),
        1e-12,
        "(a ⊗ b) v == a (b v)",
    )


@given(rv=rotvecs())
def test_convention_rotation_vector_matches_scipy(rv: torch.Tensor) -> None:
    q = axis_angle_to_quaternion(rv)
    ref = torch.from_numpy(Rotation.from_rotvec(rv.numpy()).as_quat(scalar_first=True))
    close_up_to_sign(q, ref, 1e-12, "axis_angle_to_quaternion vs scipy from_rotvec")


@given(q=quaternions())
def test_conjugate_is_inverse(q: torch.Tensor) -> None:
    e = quaternion_multiply(q, quaternion_conjugate(q))
    assert_close(e, torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=F64), 1e-12, "q ⊗ q* == identity")


# ---------------------------------------------------------------- round trips


@given(rv=rotvecs())
def test_roundtrip_axis_angle_quaternion(rv: torch.Tensor) -> None:
    q = axis_angle_to_quaternion(rv)
    assert_close(q.norm(), torch.tensor(1.0, dtype=F64), 1e-12, "unit norm")
    back = quaternion_to_axis_angle(q)
    angle = float(rv.norm())
    if angle < math.pi - 1e-9:
        assert_close(back, rv, 1e-9, f"rotvec round trip at angle {angle!r}")
    else:  # at π, r and −r are the same rotation; either may come back
        d = min(float((back - rv).abs().max()), float((back + rv).abs().max()))
        assert d < 1e-9, f"rotvec round trip at angle π: worst difference {d:.3g}"
    assert_close(
        quaternion_to_matrix(axis_angle_to_quaternion(back)),
        quaternion_to_matrix(q),
        1e-12,
        "same rotation after the round trip",
    )


@given(q=quaternions())
def test_roundtrip_quaternion_matrix(q: torch.Tensor) -> None:
    back = matrix_to_quaternion(quaternion_to_matrix(q))
    close_up_to_sign(back, q, 1e-12, "matrix_to_quaternion(quaternion_to_matrix(q)) == ±q")
    assert float(back[0]) >= 0.0
    if abs(float(q[0])) > 1e-9:  # at w ≈ 0 the canonical sign is decided by round-off
        assert_close(back, canonical_quaternion(q), 1e-12, "canonical sign survives the round trip")


@given(rv=rotvecs())
def test_roundtrip_matrix_quaternion_singular_angles(rv: torch.Tensor) -> None:
    """Start from a matrix (via scipy) at angles 0, 1e-7, near π and π."""
    m = torch.from_numpy(Rotation.from_rotvec(rv.numpy()).as_matrix())
    q = matrix_to_quaternion(m)
    assert float(q[0]) >= 0.0
    assert_close(
        quaternion_to_matrix(q), m, 1e-12, f"matrix round trip at angle {float(rv.norm())!r}"
    )
    assert_close(quaternion_angle(q), rv.norm(), 1e-7, "angle survives the round trip")


@pytest.mark.parametrize("angle", SPECIAL_ANGLES)
def test_roundtrip_all_paths_float32(angle: float) -> None:
    axis = torch.tensor([1.0, 2.0, -0.5]) / math.sqrt(5.25)
    rv = axis * angle
    q = axis_angle_to_quaternion(rv)
    m = quaternion_to_matrix(q)
    q2 = matrix_to_quaternion(m)
    assert q.dtype == m.dtype == q2.dtype == torch.float32
    close_up_to_sign(q2, q, 1e-6, f"float32 quaternion → matrix → quaternion at angle {angle}")
    assert_close(
        quaternion_to_matrix(axis_angle_to_quaternion(quaternion_to_axis_angle(q))),
        m,
        1e-6,
        f"float32 quaternion → rotvec → matrix at angle {angle}",
    )


@given(q=quaternions().filter(lambda q: 0.1 < quaternion_angle(q) < math.pi - 0.1))
def test_matrix_to_quaternion_equals_paper_eqs_1_2(q: torch.Tensor) -> None:
    """Shepperd's method equals the paper's eqs. (1–2) where those are well conditioned."""
    m = quaternion_to_matrix(q)
    close_up_to_sign(
        matrix_to_quaternion(m),
        paper_matrix_to_quaternion(m),
        1e-12,
        "matrix_to_quaternion vs eqs. (1–2)",
    )


def test_matrix_to_quaternion_identity_is_paper_theta_zero() -> None:
    """Eq. (1) at θ = 0 (no axis): the identity quaternion."""
    for dtype in (torch.float32, F64):
        q = matrix_to_quaternion(torch.eye(3, dtype=dtype))
        assert q.tolist() == [1.0, 0.0, 0.0, 0.0]


# ---------------------------------------------------------------- canonical sign and double cover


@given(q=quaternions())
def test_canonical_sign(q: torch.Tensor) -> None:
    c = canonical_quaternion(q)
    assert float(c[0]) >= 0.0
    close_up_to_sign(c, q, 0.0, "canonical is ±q")
    assert torch.equal(c, canonical_quaternion(-q)), "canonical(q) == canonical(−q)"
    assert torch.equal(c, canonical_quaternion(c)), "idempotent"


@pytest.mark.parametrize(
    ("q", "expected"),
    [
        ([0.0, -1.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]),
        ([-0.0, 0.0, -0.6, 0.8], [0.0, 0.0, 0.6, -0.8]),
        ([0.0, 0.0, 0.0, -1.0], [0.0, 0.0, 0.0, 1.0]),
        ([0.0, 0.6, -0.8, 0.0], [0.0, 0.6, -0.8, 0.0]),
    ],
    ids=["x-decides", "y-decides-negzero-w", "z-decides", "already-canonical"],
)
def test_canonical_tie_break_at_w_zero(q: list[float], expected: list[float]) -> None:
    """At w = 0 the first non-zero of (x, y, z) is made positive (deterministic for q and −q)."""
    t = torch.tensor(q, dtype=F64)
    for s in (t, -t):
        assert canonical_quaternion(s).tolist() == expected


@given(q=quaternions())
def test_double_cover(q: torch.Tensor) -> None:
    assert_close(
        quaternion_to_axis_angle(-q), quaternion_to_axis_angle(q), 0.0, "rotvec(−q) == rotvec(q)"
    )
    assert float(geodesic_angle(q, -q)) < 1e-7, "geodesic_angle(q, −q) == 0"
    assert_close(quaternion_angle(-q), quaternion_angle(q), 0.0, "angle(−q) == angle(q)")
    assert_close(quaternion_to_matrix(-q), quaternion_to_matrix(q), 1e-15, "R(−q) == R(q)")


@given(a=quaternions(), b=quaternions())
def test_geodesic_angle_matches_matrices(a: torch.Tensor, b: torch.Tensor) -> None:
    ra, rb = quaternion_to_matrix(a), quaternion_to_matrix(b)
    cos = ((ra.T @ rb).trace() - 1) / 2
    ref = torch.acos(cos.clamp(-1, 1))
    atol = (
        1e-6 if 1e-3 < float(ref) < math.pi - 1e-3 else 1e-4
    )  # acos is ill conditioned at 0 and π
    assert_close(geodesic_angle(a, b), ref, atol, "geodesic angle vs arccos((tr RaᵀRb − 1)/2)")
    assert_close(geodesic_angle(a, b), geodesic_angle(b, a), 1e-12, "symmetric")
    assert_close(geodesic_angle(-a, b), geodesic_angle(a, b), 1e-12, "sign-invariant")


@pytest.mark.parametrize("angle", SPECIAL_ANGLES)
def test_quaternion_angle_singular(angle: float) -> None:
    q = axis_angle_to_quaternion(torch.tensor([0.0, angle, 0.0], dtype=F64))
    assert_close(quaternion_angle(q), torch.tensor(angle, dtype=F64), 1e-12, f"angle {angle}")


# ---------------------------------------------------------------- apply


@given(q=quaternions(), v=st.tuples(*[st.floats(-10, 10) for _ in range(3)]))
def test_quaternion_apply_equals_matrix(q: torch.Tensor, v: tuple[float, float, float]) -> None:
    vt = torch.tensor(v, dtype=F64)
    assert_close(quaternion_apply(q, vt), quaternion_to_matrix(q) @ vt, 1e-11, "q v q* vs R v")


@pytest.mark.parametrize(
    ("qshape", "vshape"),
    [((), (5,)), ((5,), ()), ((5,), (5,)), ((2, 1), (1, 7)), ((3, 4, 5), (4, 5))],
)
def test_quaternion_apply_broadcasts(qshape: tuple[int, ...], vshape: tuple[int, ...]) -> None:
    g = torch.Generator().manual_seed(1)
    q = random_quaternion(*qshape, generator=g, dtype=F64)
    v = torch.randn(*vshape, 3, generator=g, dtype=F64)
    out = quaternion_apply(q, v)
    ref = (quaternion_to_matrix(q) @ v.unsqueeze(-1)).squeeze(-1)
    assert out.shape == ref.shape == (*torch.broadcast_shapes(qshape, vshape), 3)
    assert_close(out, ref, 1e-12, f"broadcast {qshape} × {vshape}")


# ---------------------------------------------------------------- batch shapes and dtypes


@pytest.mark.parametrize("shape", SHAPES, ids=SHAPE_IDS)
def test_shapes_and_dtypes(
    shape: tuple[int, ...], dtype: torch.dtype, device: torch.device
) -> None:
    g = torch.Generator().manual_seed(2)
    q = random_quaternion(*shape, generator=g, dtype=dtype, device=device)
    rv = torch.randn(*shape, 3, generator=g, dtype=torch.float64).to(dtype=dtype, device=device)
    outs = {
        "random_quaternion": (q, (*shape, 4)),
        "canonical_quaternion": (canonical_quaternion(q), (*shape, 4)),
        "quaternion_conjugate": (quaternion_conjugate(q), (*shape, 4)),
        "quaternion_multiply": (quaternion_multiply(q, q), (*shape, 4)),
        "quaternion_to_matrix": (quaternion_to_matrix(q), (*shape, 3, 3)),
        "matrix_to_quaternion": (matrix_to_quaternion(quaternion_to_matrix(q)), (*shape, 4)),
        "axis_angle_to_quaternion": (axis_angle_to_quaternion(rv), (*shape, 4)),
        "quaternion_to_axis_angle": (quaternion_to_axis_angle(q), (*shape, 3)),
        "quaternion_angle": (quaternion_angle(q), shape),
        "geodesic_angle": (geodesic_angle(q, q), shape),
        "quaternion_apply": (quaternion_apply(q, rv), (*shape, 3)),
        "slerp": (slerp(q, canonical_quaternion(-q), 0.5), (*shape, 4)),
    }
    for name, (out, want) in outs.items():
        assert out.shape == torch.Size(want), f"{name}: shape {tuple(out.shape)}, expected {want}"
        assert out.dtype == dtype, f"{name}: dtype {out.dtype}, expected {dtype}"
        assert out.device.type == device.type, f"{name}: device {out.device}, expected {device}"
    # per-element results agree with the flattened computation
    flat = matrix_to_quaternion(quaternion_to_matrix(q.reshape(-1, 4))).cpu()
    assert_close(
        outs["matrix_to_quaternion"][0].reshape(-1, 4).cpu(), flat, tol(dtype), "batched == flat"
    )


@pytest.mark.parametrize("shape", [(5,), (3, 4)], ids=["5", "3x4"])
def test_mean_and_sign_consistent_shapes(shape: tuple[int, ...], dtype: torch.dtype) -> None:
    q = random_quaternion(*shape, 6, generator=torch.Generator().manual_seed(3), dtype=dtype)
    assert quaternion_mean(q).shape == (*shape, 4) and quaternion_mean(q).dtype == dtype
    assert sign_consistent(q).shape == q.shape and sign_consistent(q).dtype == dtype
    assert sign_consistent(q, sequence=True).shape == q.shape


# ---------------------------------------------------------------- gradients (float64)


@pytest.mark.parametrize(
    "rv",
    [[0.0, 0.0, 0.0], [1e-7, 0.0, -1e-7], [0.3, -0.2, 0.5], [0.0, 2.5, 1.0]],
    ids=["zero", "tiny", "generic", "large"],
)
def test_gradcheck_axis_angle_to_quaternion(rv: list[float]) -> None:
    x = torch.tensor(rv, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(axis_angle_to_quaternion, (x,))
    if rv == [0.0, 0.0, 0.0]:
        (jac,) = torch.autograd.functional.jacobian(axis_angle_to_quaternion, (x,))
        ref = torch.cat((torch.zeros(1, 3, dtype=F64), 0.5 * torch.eye(3, dtype=F64)))
        assert_close(jac, ref, 1e-12, "Jacobian at the zero rotation is [0; I/2]")


def test_gradcheck_quaternion_to_matrix() -> None:
    q = random_quaternion(4, generator=torch.Generator().manual_seed(4), dtype=F64).requires_grad_()
    assert torch.autograd.gradcheck(quaternion_to_matrix, (q,))


def test_gradcheck_matrix_to_quaternion_away_from_singularities() -> None:
    rv = torch.tensor([[0.5, 0.2, -0.3], [0.0, 1.5, 0.4], [-1.0, 0.8, 1.2]], dtype=F64)
    assert bool(((rv.norm(dim=-1) > 0.1) & (rv.norm(dim=-1) < math.pi - 0.5)).all())
    m = quaternion_to_matrix(axis_angle_to_quaternion(rv)).requires_grad_()
    assert torch.autograd.gradcheck(matrix_to_quaternion, (m,))


# ---------------------------------------------------------------- sampling


def test_random_quaternion_is_uniform() -> None:
    """Haar measure: angle CDF (θ − sin θ)/π (KS test), E[R] = 0, unit norm, w >= 0."""
    q = random_quaternion(20000, generator=torch.Generator().manual_seed(5), dtype=F64)
    assert_close(q.norm(dim=-1), torch.ones(1, dtype=F64), 1e-12, "unit norm")
    assert bool((q[:, 0] >= 0).all())
    theta = quaternion_angle(q).numpy()
    res = stats.kstest(theta, lambda t: (t - np.sin(t)) / np.pi)
    assert res.pvalue > 1e-3, (
        f"angle distribution: KS statistic {res.statistic:.4g}, p = {res.pvalue:.3g}"
    )
    mean_r = quaternion_to_matrix(q).mean(0)
    assert_close(mean_r, torch.zeros(3, 3, dtype=F64), 0.03, "E[R] == 0")  # 1/sqrt(3·20000) ≈ 0.004
    axes = quaternion_apply(q, torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    assert_close(axes.mean(0), torch.zeros(3, dtype=F64), 0.03, "rotated +z is uniform on S²")


def test_random_quaternion_seeded_and_typed(dtype: torch.dtype) -> None:
    a = random_quaternion(3, generator=torch.Generator().manual_seed(6), dtype=dtype)
    b = random_quaternion(3, generator=torch.Generator().manual_seed(6), dtype=dtype)
    assert torch.equal(a, b) and a.dtype == dtype and a.shape == (3, 4)
    assert random_quaternion(generator=torch.Generator().manual_seed(6)).shape == (4,)


# ---------------------------------------------------------------- mean and sign consistency


def _cloud(seed: int, n: int = 40, spread: float = 0.4) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centre = random_quaternion(generator=g, dtype=F64)
    rv = spread * torch.randn(n, 3, generator=g, dtype=F64)
    return canonical_quaternion(quaternion_multiply(centre, axis_angle_to_quaternion(rv)))


def _signs(mask: int, n: int) -> torch.Tensor:
    """``(n, 1)`` signs, −1 where bit i of ``mask`` is set."""
    bits = torch.tensor([(mask >> i) & 1 for i in range(n)], dtype=torch.bool)
    return torch.where(bits, -1.0, 1.0).to(F64).unsqueeze(-1)


# eigh-based means are slow under thread contention: fewer examples, same properties
@settings(max_examples=20)
@given(seed=st.integers(0, 10_000), mask=st.integers(0, 2**40 - 1))
def test_quaternion_mean_is_sign_invariant(seed: int, mask: int) -> None:
    q = _cloud(seed)
    fixed = sign_consistent(q)
    s = _signs(mask, 40)
    ref = quaternion_mean(fixed)
    assert_close(quaternion_mean(q * s), ref, 1e-10, "mean of a mixed-sign cloud")
    assert_close(
        quaternion_mean(q * s), quaternion_mean(q), 1e-10, "invariant to flipping a subset"
    )
    # for a tight, sign-fixed cloud the chordal mean is the normalised arithmetic mean (to O(spread²))
    am = fixed.mean(0)
    close_up_to_sign(ref, am / am.norm(), 0.05, "chordal mean ≈ normalised arithmetic mean")
    assert float(ref[0]) >= 0.0


def test_quaternion_mean_weights_and_single_sample() -> None:
    q = _cloud(7, n=5)
    assert_close(quaternion_mean(q[:1]), canonical_quaternion(q[0]), 1e-12, "mean of one sample")
    w = torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0], dtype=F64)
    assert_close(
        quaternion_mean(q, w), canonical_quaternion(q[0]), 1e-12, "one-hot weights pick a sample"
    )
    with pytest.raises(ValueError, match="N >= 1"):
        quaternion_mean(torch.zeros(0, 4, dtype=F64))
    with pytest.raises(ValueError, match="N >= 1"):
        quaternion_mean(q[0])


@settings(max_examples=20)
@given(seed=st.integers(0, 10_000), mask=st.integers(0, 2**40 - 1))
def test_sign_consistent_cloud(seed: int, mask: int) -> None:
    q = _cloud(seed) * _signs(mask, 40)
    out = sign_consistent(q)
    close_up_to_sign(out, q, 0.0, "each row is ±q")
    dots = out @ quaternion_mean(q)
    assert float(dots.min()) >= 0.0, (
        f"dot with the mean {float(dots.min()):.3g} at {int(dots.argmin())}"
    )
    ref = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=F64)
    assert float((sign_consistent(q, ref) @ ref).min()) >= 0.0, "explicit reference"


@settings(max_examples=30)
@given(seed=st.integers(0, 10_000), mask=st.integers(0, 2**50 - 1))
def test_sign_consistent_sequence(seed: int, mask: int) -> None:
    """A smooth path through many turns (the mean is meaningless): consecutive dots >= 0."""
    g = torch.Generator().manual_seed(seed)
    steps = 0.3 * torch.randn(50, 3, generator=g, dtype=F64)
    q = [random_quaternion(generator=g, dtype=F64)]
    for s in steps[1:]:
        q.append(quaternion_multiply(q[-1], axis_angle_to_quaternion(s)))
    path = torch.stack(q) * _signs(mask, 50)
    out = sign_consistent(path, sequence=True)
    close_up_to_sign(out, path, 0.0, "each row is ±q")
    dots = (out[1:] * out[:-1]).sum(-1)
    assert float(dots.min()) >= 0.0, (
        f"consecutive dot {float(dots.min()):.3g} at step {int(dots.argmin())}"
    )
    assert float(out[0, 0]) >= 0.0, "first sample keeps w >= 0"
    batched = sign_consistent(torch.stack((path, -path)), sequence=True)
    assert_close(batched[0], out, 0.0, "batched sequence 0")
    assert_close(batched[1], out, 0.0, "batched sequence 1 (all flipped)")


# ---------------------------------------------------------------- slerp


@given(a=quaternions(), b=quaternions())
def test_slerp_properties(a: torch.Tensor, b: torch.Tensor) -> None:
    t = torch.linspace(0, 1, 11, dtype=F64)
    path = slerp(a, b, t)
    assert path.shape == (11, 4)
    assert_close(path.norm(dim=-1), torch.ones(1, dtype=F64), 1e-12, "unit norm")
    close_up_to_sign(path[0], a, 1e-12, "slerp(t=0) == q0")
    close_up_to_sign(path[-1], b, 1e-12, "slerp(t=1) == ±q1")
    total = geodesic_angle(a, b)
    assert float(total) <= math.pi + 1e-12
    # constant angular speed along the shorter arc
    assert_close(geodesic_angle(a, path), t * total, 1e-6, "angle from q0 grows linearly in t")
    assert_close(
        geodesic_angle(path, b), (1 - t) * total, 1e-6, "angle to q1 shrinks linearly in t"
    )
    # shorter arc: the sign of q1 does not matter (at a · b = 0 both arcs are equally short)
    if abs(float(a @ b)) > 1e-9:
        assert_close(slerp(a, -b, t), path, 1e-12, "slerp(q0, −q1) == slerp(q0, q1)")


def test_slerp_identical_endpoints_and_scalar_t() -> None:
    q = random_quaternion(generator=torch.Generator().manual_seed(8), dtype=F64)
    for t in (0.0, 0.25, 1.0):
        assert_close(slerp(q, q, t), q, 1e-12, f"slerp(q, q, {t})")
        assert_close(slerp(q, -q, t), q, 1e-12, f"slerp(q, −q, {t})")


# ------------------------------------------------------------------------------ swing and twist

SWING_SHAPES = [(), (3, 4, 5)]
SWING_SHAPE_IDS = ["scalar", "3x4x5"]
SWING_DTYPES = [torch.float32, torch.float64]


def _unit_from(values: list[float], shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """Hypothesis draws → unit quaternions ``(*shape, 4)`` (rows repeat the drawn values)."""
    n = math.prod(shape)
    v = torch.tensor(values, dtype=F64).reshape(-1, 4)
    v = v.repeat((n + v.shape[0] - 1) // v.shape[0], 1)[:n]
    v = v / torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    return v.reshape(*shape, 4).to(dtype)


_COMPONENTS = st.lists(
    st.floats(-1.0, 1.0, allow_nan=False, width=32), min_size=4, max_size=4
).filter(lambda c: sum(x * x for x in c) > 1e-2)


@pytest.mark.parametrize("dtype", SWING_DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("shape", SWING_SHAPES, ids=SWING_SHAPE_IDS)
@settings(max_examples=40, deadline=None)
@given(components=st.lists(_COMPONENTS, min_size=1, max_size=6))
def test_compose_after_decompose_is_identity_up_to_sign(
    shape: tuple[int, ...], dtype: torch.dtype, components: list[list[float]]
) -> None:
    from armtrack.limits.rotations import compose_swing_twist, decompose_swing_twist

    q = _unit_from([c for row in components for c in row], shape, dtype)
    th, ph, tw = decompose_swing_twist(q)
    assert th.shape == ph.shape == tw.shape == shape and th.dtype == F64
    back = compose_swing_twist(th, ph, tw)
    assert back.shape == (*shape, 4) and back.dtype == F64
    want = q.to(F64) / torch.linalg.vector_norm(q.to(F64), dim=-1, keepdim=True)
    close_up_to_sign(back.reshape(-1, 4), want.reshape(-1, 4), 1e-9, "compose(decompose(q))")
    # the double cover: -q gives the same angles (a twist of exactly ±180° may come back as ∓180°)
    for a, b in zip(decompose_swing_twist(-q), (th, ph, tw), strict=True):
        assert_close(torch.remainder(a - b + 180.0, 360.0) - 180.0, 0.0 * b, 1e-9, "decompose(-q)")


@pytest.mark.parametrize("dtype", SWING_DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("shape", SWING_SHAPES, ids=SWING_SHAPE_IDS)
@settings(max_examples=40, deadline=None)
@given(
    elev=st.floats(1.0, 179.0),
    plane=st.floats(-179.0, 179.0),
    twist=st.floats(-179.0, 179.0),
)
def test_decompose_after_compose_is_identity(
    shape: tuple[int, ...], dtype: torch.dtype, elev: float, plane: float, twist: float
) -> None:
    """Away from the singular swings (hanging arm, arm straight up) the angles come back."""
    from armtrack.limits.rotations import compose_swing_twist, decompose_swing_twist

    angles = [torch.full(shape, v, dtype=dtype) for v in (elev, plane, twist)]
    q = compose_swing_twist(*angles)
    assert q.shape == (*shape, 4)
    # float32 inputs are rounded to float32 first; the maths run in float64
    got = decompose_swing_twist(q.to(dtype))
    tol = 1e-3 if dtype == torch.float32 else 1e-8
    for g, a, name in zip(got, angles, ("elevation", "plane", "twist"), strict=True):
        assert_close(g, a.to(F64), tol, name)


def test_convention_swing_twist_axes() -> None:
    """Rest is REST_ROTATION; elevation 90° in plane 0° points the humerus lateral (+Z), plane
    90° forward (+X); positive twist turns the forearm from forward toward lateral."""
    from armtrack.limits import frames
    from armtrack.limits.rotations import REST_ROTATION, compose_swing_twist

    def rot(e: float, p: float, t: float) -> torch.Tensor:
        return quaternion_to_matrix(
            compose_swing_twist(torch.tensor(e), torch.tensor(p), torch.tensor(t))
        )

    assert frames.REST_ROTATION is REST_ROTATION
    assert_close(rot(0.0, 0.0, 0.0), REST_ROTATION, 1e-12, "rest")
    assert_close(rot(90.0, 0.0, 0.0)[:, 0], torch.tensor([0.0, 0.0, 1.0]), 1e-12, "abduction")
    assert_close(rot(90.0, 90.0, 0.0)[:, 0], torch.tensor([1.0, 0.0, 0.0]), 1e-12, "flexion")
    # the forearm (flexed 90°) is −a3 = +X at rest; external rotation of 90° turns it to +Z
    assert_close(-rot(0.0, 0.0, 90.0)[:, 2], torch.tensor([0.0, 0.0, 1.0]), 1e-12, "twist")


def test_swing_twist_accepts_matrices_and_stays_importable_from_synth() -> None:
    from armtrack.limits import synth
    from armtrack.limits.rotations import compose_swing_twist, decompose_swing_twist

    assert synth.compose_swing_twist is compose_swing_twist
    assert synth.decompose_swing_twist is decompose_swing_twist
    q = random_quaternion(3, 4, generator=torch.Generator().manual_seed(3), dtype=F64)
    for a, b in zip(
        decompose_swing_twist(quaternion_to_matrix(q)), decompose_swing_twist(q), strict=True
    ):
        assert_close(a, b, 1e-9, "matrix input")
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        decompose_swing_twist(torch.zeros(3, 5, dtype=F64))
