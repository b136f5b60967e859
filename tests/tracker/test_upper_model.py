"""The upper-body model: sizes and priors, kinematics (conventions shared with limits.frames, the
left/right mirror, batching, gradients) and the surface (distances against brute force, samples)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from armtrack.limits.frames import frames_from_markers
from armtrack.limits.rotations import (
    geodesic_angle,
    random_quaternion,
)
from armtrack.tracker.fitting.body import ArmBody, ForearmShape, UpperArmShape
from armtrack.tracker.fitting.kinematics import forward_kinematics
from armtrack.tracker.fitting.upper_body import (
    N_SIZES,
    SIZE_NAMES,
    UpperBodySizes,
    anthropometric_prior,
    prior_residuals,
    size_bounds,
    size_index,
    size_measures,
    sizes_from_tensor,
    sizes_to_tensor,
)
from armtrack.tracker.fitting.upper_kinematics import (
    N_DOF,
    PARAM_NAMES,
    UpperBodyParams,
    forward_upper_body,
    pack_params,
    unpack_params,
)
from armtrack.tracker.fitting.upper_surface import (
    N_PARTS,
    PART_NAMES,
    part_distances,
    surface_distance,
    surface_samples,
)

THORAX_MARKERS_MM = {
    "IJ": (60.0, 0.0, 0.0),
    "C7": (-60.0, 0.0, 0.0),
    "PX": (70.0, -200.0, 0.0),
    "T8": (-70.0, -200.0, 0.0),
}
F64 = torch.float64


def random_params(
    *shape: int, seed: int, dtype: torch.dtype = F64, flex_deg: tuple[float, float] = (25.0, 165.0)
) -> UpperBodyParams:
    g = torch.Generator().manual_seed(seed)
    lo, hi = flex_deg
    fields = (
        (torch.rand(*shape, 3, generator=g, dtype=F64) - 0.5) * 2.0,
        (torch.rand(*shape, 3, generator=g, dtype=F64) - 0.5) * 2000.0,
        random_quaternion(*shape, 2, generator=g, dtype=F64),
        torch.deg2rad(lo + (hi - lo) * torch.rand(*shape, 2, generator=g, dtype=F64)),
        (torch.rand(*shape, 2, generator=g, dtype=F64) - 0.5) * 3.0,
    )
    return UpperBodyParams(*(t.to(dtype) for t in fields))


# ------------------------------------------------------------------------------------ sizes


def test_sizes_vector_round_trip_and_bounds() -> None:
    s = UpperBodySizes()
    v = sizes_to_tensor(s)
    assert v.shape == (N_SIZES,) and len(SIZE_NAMES) == N_SIZES
    assert sizes_from_tensor(v) == s
    lo, hi = size_bounds()
    assert bool(((v >= lo) & (v <= hi)).all()), [
        n for n, a, b, c in zip(SIZE_NAMES, v, lo, hi, strict=True) if not b <= a <= c
    ]
    # every size inside the bounds is a valid body (the rules of UpperBodySizes hold)
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        sizes_from_tensor(lo + (hi - lo) * torch.rand(N_SIZES, generator=g, dtype=F64))


def test_sizes_refuse_bad_bodies() -> None:
    with pytest.raises(ValueError, match="thickness"):
        UpperBodySizes(hand_thickness_mm=100.0)
    with pytest.raises(ValueError, match="Z > 0"):
        UpperBodySizes(left_shoulder_mm=(-40.0, -50.0, 180.0))
    with pytest.raises(ValueError, match=r"(?i)unexpected|extra"):
        UpperBodySizes(tail_mm=3.0)  # type: ignore[call-arg]
    with pytest.raises(ValueError, match=r"shape \(29,\)"):
        sizes_from_tensor(torch.zeros(3, dtype=F64))
    with pytest.raises(KeyError, match="expected one of"):
        size_index("nose_mm")


def test_sizes_from_arm_body_keep_the_arm() -> None:
    body = ArmBody()
    s = UpperBodySizes.from_arm_body(body)
    assert s.upper_arm_length_mm == body.upper_arm.length_mm
    assert s.left_shoulder_mm == (-40.0, -50.0, -180.0)
    assert s.hand_length_mm == body.hand.offset_mm + body.hand.semi_axes_mm[0]


def test_prior_residuals_zero_at_the_mean_and_scale_with_sd() -> None:
    prior = anthropometric_prior(1750.0)
    m = torch.as_tensor(prior.mean)
    assert float(prior_residuals(m, prior).abs().max()) == 0.0
    i = size_index("upper_arm_length_mm")
    assert prior.mean[i] == pytest.approx(0.186 * 1750.0)
    bumped = m.clone()
    bumped[i] += prior.sd[i]
    r = prior_residuals(bumped[None].expand(3, 4, N_SIZES), prior)
    assert r.shape == (3, 4, N_SIZES) and float(r[..., i].min()) == pytest.approx(1.0)
    assert (prior.sd > 0).all()
    lo, hi = size_bounds()
    assert bool(((m > lo) & (m < hi)).all())
    with pytest.raises(ValueError, match="stature"):
        anthropometric_prior(500.0)


# ------------------------------------------------------------------------------- kinematics


def test_convention_right_arm_is_the_single_arm_model() -> None:
    """The right arm is posed exactly as tracker.fitting.kinematics poses its one arm."""
    p = random_params(16, seed=1)
    s = UpperBodySizes()
    pose = forward_upper_body(p, s)
    body = ArmBody(
        shoulder_offset_mm=s.right_shoulder_mm,
        upper_arm=UpperArmShape(length_mm=s.upper_arm_length_mm),
        forearm=ForearmShape(length_mm=s.forearm_length_mm),
    )
    one = forward_kinematics(p.shoulder_q[:, 0], p.elbow_rad[:, 0], body, pose.T_world_thorax)
    for a, b in (
        (pose.shoulder_mm, one.shoulder_mm),
        (pose.elbow_mm, one.elbow_mm),
        (pose.wrist_mm, one.wrist_mm),
    ):
        assert float((a[:, 0] - b).abs().max()) < 1e-9
    assert float((pose.R_world_fore[:, 0] - one.R_world_fore).abs().max()) < 1e-12


@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=15)
def test_convention_left_arm_as_limits_frames_mirrors_it(seed: int) -> None:
    """Markers on the posed left arm give back, through frames_from_markers(side='left'), the
    left shoulder quaternion and elbow flexion the body was posed with."""
    p = random_params(8, seed=seed)
    pose = forward_upper_body(p, UpperBodySizes())
    T = pose.T_world_thorax
    markers = {
        "shoulder": pose.shoulder_mm[:, 1],
        "elbow": pose.elbow_mm[:, 1],
        "wrist": pose.wrist_mm[:, 1],
    }
    for name, m in THORAX_MARKERS_MM.items():
        markers[name] = (T[:, :3, :3] @ torch.tensor(m, dtype=F64))[..., :] + T[:, :3, 3]
    frames = frames_from_markers(markers, side="left", reference="isb")
    assert bool(frames.valid.all()), frames.reasons
    err = geodesic_angle(frames.quaternions, p.shoulder_q[:, 1])
    assert float(err.max()) < 1e-7, f"worst {float(err.max()):.3g} rad at {int(err.argmax())}"
    flex = torch.rad2deg(p.elbow_rad[:, 1])
    assert float((frames.elbow_flexion_deg - flex).abs().max()) < 1e-6


def _mirror_world(v: torch.Tensor) -> torch.Tensor:
    return v * torch.tensor([1.0, 1.0, -1.0], dtype=v.dtype)


@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=15)
def test_mirrored_parameters_give_the_mirrored_body(seed: int) -> None:
    """Swap the arms' parameters and reflect the thorax pose across the world's Z = 0 plane: the
    body (joints, every part's distance field) is the mirror image, right and left swapped."""
    p = random_params(5, seed=seed)
    s = UpperBodySizes(
        right_shoulder_mm=(-30.0, -60.0, 170.0), left_shoulder_mm=(-30.0, -60.0, -170.0)
    )
    flip = [1, 0]
    pm = UpperBodyParams(
        thorax_rotvec=p.thorax_rotvec * torch.tensor([-1.0, -1.0, 1.0], dtype=F64),
        thorax_translation_mm=_mirror_world(p.thorax_translation_mm),
        shoulder_q=p.shoulder_q[:, flip],
        elbow_rad=p.elbow_rad[:, flip],
        pronation_rad=p.pronation_rad[:, flip],
    )
    a, b = forward_upper_body(p, s), forward_upper_body(pm, s)
    for name in ("shoulder_mm", "elbow_mm", "wrist_mm", "hand_mm"):
        diff = (_mirror_world(getattr(a, name)[:, flip]) - getattr(b, name)).abs().max()
        assert float(diff) < 1e-9, name
    g = torch.Generator().manual_seed(seed)
    pts = a.shoulder_mm[:, :1] + (torch.rand(5, 200, 3, generator=g, dtype=F64) - 0.5) * 1200.0
    da = part_distances(pts, a)
    db = part_distances(_mirror_world(pts), b)
    part_flip = [0, 1, 2, 3, 7, 8, 9, 4, 5, 6]
    assert float((da[..., part_flip] - db).abs().max()) < 1e-8


@pytest.mark.parametrize("shape", [(), (3, 4)])
def test_shapes_dtypes_devices(
    shape: tuple[int, ...], dtype: torch.dtype, device: torch.device
) -> None:
    p = random_params(*shape, seed=2, dtype=dtype)
    p = UpperBodyParams(
        *(
            getattr(p, f).to(device)
            for f in (
                "thorax_rotvec",
                "thorax_translation_mm",
                "shoulder_q",
                "elbow_rad",
                "pronation_rad",
            )
        )
    )
    pose = forward_upper_body(p, UpperBodySizes())
    assert pose.joints_mm.shape == (*shape, 6, 3) and pose.R_world_hand.shape == (*shape, 2, 3, 3)
    assert pose.joints_mm.dtype == dtype and pose.joints_mm.device.type == device.type
    pts = torch.zeros(*shape, 7, 3, dtype=dtype, device=device)
    assert part_distances(pts, pose).shape == (*shape, 7, N_PARTS)
    assert surface_distance(torch.zeros(7, 3, dtype=dtype, device=device), pose).shape == (
        *shape,
        7,
    )
    smp = surface_samples(pose, density=3)
    assert smp.points_mm.shape[:-2] == shape and smp.exposed.shape == smp.points_mm.shape[:-1]
    x = pack_params(p, p.shoulder_q)
    assert x.shape == (*shape, N_DOF) and len(PARAM_NAMES) == N_DOF
    # frames are proper rotations for both arms
    for R in (pose.R_world_upper, pose.R_world_fore, pose.R_world_hand):
        eye = torch.eye(3, dtype=dtype, device=device)
        tol = 1e-4 if dtype == torch.float32 else 1e-10
        assert float((R.transpose(-1, -2) @ R - eye).abs().max()) < tol
        assert float((torch.linalg.det(R) - 1.0).abs().max()) < tol


def test_sizes_broadcast_with_the_batch() -> None:
    p = random_params(4, seed=3)
    sz = sizes_to_tensor(UpperBodySizes()).expand(2, 1, N_SIZES)
    assert forward_upper_body(p, sz).joints_mm.shape == (2, 4, 6, 3)
    with pytest.raises(ValueError, match="broadcast"):
        forward_upper_body(p, sz.expand(2, 3, N_SIZES))


@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=20)
def test_pack_unpack_round_trip(seed: int) -> None:
    p = random_params(6, seed=seed)
    g = torch.Generator().manual_seed(seed)
    # a reference within ~60° of the pose
    small = (torch.rand(6, 2, 3, generator=g, dtype=F64) - 0.5) * 1.5
    ref = unpack_params(
        torch.cat(
            (
                torch.zeros(6, 6, dtype=F64),
                torch.cat((small, torch.zeros(6, 2, 2, dtype=F64)), -1).reshape(6, 10),
            ),
            -1,
        ),
        p.shoulder_q,
    ).shoulder_q
    x = pack_params(p, ref)
    back = unpack_params(x, ref)
    assert float(geodesic_angle(back.shoulder_q, p.shoulder_q).max()) < 1e-9
    for f in ("thorax_rotvec", "thorax_translation_mm", "elbow_rad", "pronation_rad"):
        assert torch.allclose(getattr(back, f), getattr(p, f), atol=1e-12)
    assert torch.allclose(pack_params(back, ref), x, atol=1e-9)


def test_convention_pronation() -> None:
    """Forearm forward from a hanging arm: π = 0 the hand is upright (thickness sideways, thumb
    up); π = +90° the palm (hand −y) faces down, for both arms."""
    p = UpperBodyParams.neutral()
    pose = forward_upper_body(p, UpperBodySizes())
    y0 = pose.R_world_hand[..., :, 1]
    assert torch.allclose(y0.abs(), torch.tensor([[0.0, 0.0, 1.0]] * 2, dtype=F64), atol=1e-12)
    q = UpperBodyParams(
        p.thorax_rotvec,
        p.thorax_translation_mm,
        p.shoulder_q,
        p.elbow_rad,
        torch.full((2,), math.pi / 2, dtype=F64),
    )
    palm = -forward_upper_body(q, UpperBodySizes()).R_world_hand[..., :, 1]
    assert torch.allclose(palm, torch.tensor([[0.0, -1.0, 0.0]] * 2, dtype=F64), atol=1e-12)
    # and the palm faces the body's midline at π = 0 (−Z for the right arm, +Z for the left)
    assert torch.allclose(
        -y0, torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]], dtype=F64), atol=1e-12
    )


def test_pronation_is_observable_on_the_hand() -> None:
    p = UpperBodyParams.neutral()
    pose = forward_upper_body(p, UpperBodySizes())
    # a point beside the right hand's face, 40 mm lateral of its centre
    pt = pose.hand_mm[:1] + torch.tensor([[0.0, 0.0, 40.0]], dtype=F64)
    q = UpperBodyParams(
        p.thorax_rotvec,
        p.thorax_translation_mm,
        p.shoulder_q,
        p.elbow_rad,
        torch.tensor([math.pi / 2, 0.0], dtype=F64),
    )
    i = PART_NAMES.index("right_hand")
    d0 = part_distances(pt, pose)[0, i]
    d1 = part_distances(pt, forward_upper_body(q, UpperBodySizes()))[0, i]
    assert float(d0) == pytest.approx(40.0 - 15.0) and float(d1) < 0.0


def test_gradcheck_kinematics() -> None:
    p = random_params(2, seed=4)
    ref = p.shoulder_q
    x = pack_params(p, ref).clone().requires_grad_()
    sz = sizes_to_tensor(UpperBodySizes()).clone().requires_grad_()

    def f(x: torch.Tensor, sz: torch.Tensor) -> torch.Tensor:
        pose = forward_upper_body(unpack_params(x, ref), sz)
        return torch.cat(
            (pose.joints_mm.reshape(-1), pose.hand_mm.reshape(-1), pose.R_world_hand.reshape(-1))
        )

    assert torch.autograd.gradcheck(f, (x, sz), eps=1e-6, atol=1e-5)


def test_gradcheck_surface_distances() -> None:
    p = random_params(seed=5)
    ref = p.shoulder_q
    x = pack_params(p, ref).clone().requires_grad_()
    sz = sizes_to_tensor(UpperBodySizes()).clone().requires_grad_()
    pose0 = forward_upper_body(p, UpperBodySizes())
    smp = surface_samples(pose0, density=2)
    g = torch.Generator().manual_seed(5)
    pick = torch.randperm(smp.points_mm.shape[0], generator=g)[:24]
    off = 20.0 * (torch.rand(24, 1, generator=g, dtype=F64) - 0.3)
    pts = (smp.points_mm[pick] + off * smp.normals[pick]).detach()

    def f(x: torch.Tensor, sz: torch.Tensor) -> torch.Tensor:
        return part_distances(pts, forward_upper_body(unpack_params(x, ref), sz)).reshape(-1)

    assert torch.autograd.gradcheck(f, (x, sz), eps=1e-6, atol=1e-5, fast_mode=True)

    def samples(x: torch.Tensor, sz: torch.Tensor) -> torch.Tensor:
        smp = surface_samples(forward_upper_body(unpack_params(x, ref), sz), density=2)
        return smp.points_mm[pick].reshape(-1)

    assert torch.autograd.gradcheck(samples, (x, sz), eps=1e-6, atol=1e-5, fast_mode=True)


# ---------------------------------------------------------------------------------- surface


def _exact_ellipsoid_distance(u: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Exact signed distance of points ``u (N, 3)`` (ellipsoid axes) by bisection on the
    Lagrange parameter (Eberly): the closest point is ``a² u / (a² + t)``."""
    inside = ((u / a) ** 2).sum(-1) < 1.0
    lo = np.where(inside, -(a.min() ** 2) + 1e-12, 0.0)
    hi = np.where(inside, 0.0, 10.0 * np.linalg.norm(u, axis=-1) * a.max())
    for _ in range(200):
        t = 0.5 * (lo + hi)
        g = ((a * u / (a * a + t[:, None])) ** 2).sum(-1) - 1.0
        lo, hi = np.where(g > 0, t, lo), np.where(g > 0, hi, t)
    x = a * a * u / (a * a + t[:, None])
    d = np.linalg.norm(u - x, axis=-1)
    return np.where(inside, -d, d)


def _near_surface_points(
    pose, n_offsets: int, seed: int, lo: float, hi: float, density: int = 5
) -> torch.Tensor:
    smp = surface_samples(pose, density=density)
    g = torch.Generator().manual_seed(seed)
    k = smp.points_mm.shape[-2]
    off = lo + (hi - lo) * torch.rand(n_offsets, k, 1, generator=g, dtype=F64)
    jitter = (torch.rand(n_offsets, k, 3, generator=g, dtype=F64) - 0.5) * 10.0
    return (smp.points_mm + off * smp.normals + jitter).reshape(-1, 3)


def test_ellipsoid_approximation_error() -> None:
    """The torso's distance is within 0.1 mm of the exact one up to 5 mm from its surface and
    within 1.5 mm up to 20 mm (the module docstring's claim), and of the right sign everywhere."""
    s = UpperBodySizes()
    pose = forward_upper_body(random_params(seed=6), s)
    pts = _near_surface_points(pose, 3, 6, -40.0, 40.0)
    approx = part_distances(pts, pose)[:, 0].numpy()
    R, t = pose.R_world_thorax, pose.T_world_thorax[:3, 3]
    c = torch.tensor([*s.torso_centre_mm, 0.0], dtype=F64)
    u = ((pts - t) @ R - c).numpy()
    exact = _exact_ellipsoid_distance(u, np.asarray(s.torso_semi_axes_mm))
    for width, tol in ((5.0, 0.1), (20.0, 1.5)):
        band = np.abs(exact) <= width
        err = np.abs(approx - exact)[band]
        assert band.sum() > 50 and err.max() < tol, f"within {width} mm: worst {err.max():.3f} mm"
    assert (np.sign(approx) == np.sign(exact)).all()


def _brute_force_parts(pts: torch.Tensor, pose) -> torch.Tensor:
    """Every part but the torso by brute force: the distance to a dense sampling of its skeleton
    (segment, centre, rectangle) minus its radius."""
    R, t = pose.R_world_thorax, pose.T_world_thorax[:3, 3]
    sz = UpperBodySizes()

    def w(p):
        return p @ R.T + t

    def seg(a, b, r):
        k = torch.linspace(0.0, 1.0, 2001, dtype=F64)[:, None]
        sk = a + k * (b - a)
        return torch.cdist(pts, sk).amin(-1) - r

    gc = torch.tensor([*sz.girdle_centre_mm, 0.0], dtype=F64)
    h = torch.tensor([0.0, 0.0, sz.girdle_half_length_mm], dtype=F64)
    nb = torch.tensor([*sz.neck_base_mm, 0.0], dtype=F64)
    nt = nb + torch.tensor([0.0, sz.neck_length_mm, 0.0], dtype=F64)
    out = [
        seg(w(gc - h), w(gc + h), sz.girdle_radius_mm),
        seg(w(nb), w(nt), sz.neck_radius_mm),
        torch.linalg.vector_norm(
            pts - w(torch.tensor([*sz.head_centre_mm, 0.0], dtype=F64)), dim=-1
        )
        - sz.head_radius_mm,
    ]
    th = sz.hand_thickness_mm
    fx = torch.linspace(-0.5, 0.5, 301, dtype=F64) * (sz.hand_length_mm - th)
    fz = torch.linspace(-0.5, 0.5, 151, dtype=F64) * (sz.hand_width_mm - th)
    gx, gz = torch.meshgrid(fx, fz, indexing="ij")
    rect = torch.stack((gx.reshape(-1), torch.zeros(gx.numel(), dtype=F64), gz.reshape(-1)), -1)
    for k in range(2):
        out.append(seg(pose.shoulder_mm[k], pose.elbow_mm[k], sz.upper_arm_radius_mm))
        out.append(seg(pose.elbow_mm[k], pose.wrist_mm[k], sz.forearm_radius_mm))
        hand_pts = rect @ pose.R_world_hand[k].T + pose.hand_mm[k]
        out.append(torch.cdist(pts, hand_pts).amin(-1) - 0.5 * th)
    return torch.stack(out, -1)


def test_surface_distance_against_brute_force() -> None:
    pose = forward_upper_body(random_params(seed=7), UpperBodySizes())
    pts = _near_surface_points(pose, 1, 7, -10.0, 60.0, density=3)
    d = part_distances(pts, pose)
    ref = _brute_force_parts(pts, pose)
    err = (d[:, 1:] - ref).abs()
    worst = int(err.max(0).values.argmax())
    assert float(err.max()) < 0.5, f"worst {float(err.max()):.3f} mm on {PART_NAMES[1 + worst]}"
    # the combined distance is the minimum of the parts
    assert torch.equal(surface_distance(pts, pose), d.amin(-1))


def test_samples_lie_on_the_surface_with_outward_normals() -> None:
    pose = forward_upper_body(random_params(seed=8), UpperBodySizes())
    smp = surface_samples(pose, density=4)
    x = smp.points_mm.detach().clone().requires_grad_()
    own = part_distances(x, pose).gather(-1, smp.part[:, None])[:, 0]
    assert float(own.detach().abs().max()) < 1e-9
    (grad,) = torch.autograd.grad(own.sum(), x)
    assert (
        float((torch.nn.functional.normalize(grad, dim=-1) - smp.normals).norm(dim=-1).max()) < 1e-9
    )
    assert set(smp.part.tolist()) == set(range(N_PARTS))
    # the upper arms' shoulder caps are partly inside the girdle: not exposed
    assert not bool(smp.exposed.all()) and bool(smp.exposed.any())


def test_size_measures() -> None:
    m = size_measures(UpperBodySizes())
    assert m["shoulder_breadth_mm"] == pytest.approx(360.0)
    assert m == size_measures(sizes_to_tensor(UpperBodySizes()))
