"""The fit's fast paths pinned to their references: the compiled nearest-part kernel against
``part_distances`` with autograd, the compiled kinematics against ``forward_upper_body`` and
``part_shapes``, the closed-form frame velocities (and their compiled version) against central differences of
the kinematics,
the rigid-motion Jacobian against forward-mode autograd through the whole objective, and the
model → data samples moved as rigid templates against ``surface_samples`` posed afresh."""

from __future__ import annotations

import math

import pytest
import torch

from armtrack.limits import JointLimitModel
from armtrack.limits.synth import SyntheticSubject
from armtrack.tracker.fitting.upper_body import UpperBodySizes, as_size_tensor
from armtrack.tracker.fitting.upper_distance_kernel import (
    nearest_part_distances,
    nearest_part_distances_torch,
)
from armtrack.tracker.fitting.upper_fit import TERM_NAMES, UpperFitConfig, fit_upper_body
from armtrack.tracker.fitting.upper_kinematics import (
    N_DOF,
    UpperBodyParams,
    forward_upper_body,
    frame_twists,
    pack_params,
    unpack_params,
)
from armtrack.tracker.fitting.upper_objective import _Objective
from armtrack.tracker.fitting.upper_pose_kernel import (
    fast_pose,
    fast_pose_applies,
    fast_rigid_rows,
    fast_twists,
)
from armtrack.tracker.fitting.upper_surface import (
    part_distances,
    part_frames,
    part_shapes,
    surface_samples,
)

F64 = torch.float64
SIZES = UpperBodySizes()


def random_params(batch: int, seed: int, dtype: torch.dtype = F64) -> UpperBodyParams:
    """Random poses about a standing body (thorax within ~25°, arms anywhere)."""
    g = torch.Generator().manual_seed(seed)

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g, dtype=F64)

    fields = (
        0.4 * r(batch, 3),
        torch.tensor([0.0, 0.0, 1300.0], dtype=F64) + 60.0 * r(batch, 3),
        torch.nn.functional.normalize(r(batch, 2, 4), dim=-1),
        1.2 * torch.rand(batch, 2, generator=g, dtype=F64),
        r(batch, 2),
    )
    return UpperBodyParams(*(t.to(dtype) for t in fields))


def points_near(pose_params: UpperBodyParams, n: int, seed: int) -> torch.Tensor:
    """Points on, inside and around the body (every part nearest to some)."""
    g = torch.Generator().manual_seed(seed)
    ss = surface_samples(forward_upper_body(pose_params[0], SIZES), 6)
    base = ss.points_mm[torch.randint(ss.points_mm.shape[0], (n,), generator=g)]
    return base + 40.0 * torch.randn(n, 3, generator=g, dtype=base.dtype)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_matches_part_distances(seed: int) -> None:
    params = random_params(4, seed)
    pose = forward_upper_body(params, SIZES)
    pts = points_near(params, 3000, seed)
    d, part, g = nearest_part_distances(pts, pose)
    d_ref, part_ref, g_ref = nearest_part_distances_torch(pts, pose)
    D = part_distances(pts, pose)
    assert torch.allclose(d, D.amin(-1), atol=1e-9, rtol=0)
    assert torch.equal(part, part_ref)
    assert len(torch.unique(part)) == 10  # every part is somebody's nearest
    assert torch.allclose(d, d_ref, atol=1e-9, rtol=0)
    assert torch.allclose(g, g_ref, atol=1e-9, rtol=0)
    outside = d > 1.0
    assert torch.allclose(g[outside].norm(dim=-1)[part[outside] > 0], torch.ones(1, dtype=F64))


def test_kernel_exclude_matches_masked_reference() -> None:
    params = random_params(2, 5)
    pose = forward_upper_body(params, SIZES)
    ss = surface_samples(pose[0], 4)
    d, part, _ = nearest_part_distances(ss.points_mm, pose[:1], ss.part)
    d_ref, part_ref, _ = nearest_part_distances_torch(ss.points_mm, pose[:1], ss.part)
    assert torch.allclose(d, d_ref, atol=1e-9, rtol=0)
    assert torch.equal(part, part_ref)
    assert not bool((part == ss.part).any())
    assert torch.equal(d[0] > -1.0, ss.exposed)  # the exposure test of surface_samples


def test_kernel_float32_and_batched_points() -> None:
    params = random_params(3, 7, torch.float32)
    pose = forward_upper_body(params, SIZES)
    pts = points_near(params, 500, 7).float()
    d, part, g = nearest_part_distances(pts[None].expand(3, -1, -1), pose)
    assert d.dtype == torch.float32 and g.dtype == torch.float32 and part.dtype == torch.int64
    assert torch.allclose(d, part_distances(pts, pose).amin(-1), atol=1e-3, rtol=0)


@pytest.fixture(scope="module")
def model() -> JointLimitModel:
    q = SyntheticSubject().sample_valid(3000, torch.Generator().manual_seed(0))
    return JointLimitModel.fit(q, {"guided": {"steps": 60, "refine_rounds": 0}})


def _objective(
    model: JointLimitModel, dtype: torch.dtype
) -> tuple[_Objective, torch.Tensor, torch.Tensor]:
    truth = random_params(1, 11)
    ss = surface_samples(forward_upper_body(truth, SIZES), 6)
    pts = ss.points_mm[0][ss.exposed[0]]
    x = pack_params(truth, truth.shoulder_q).repeat(3, 1)
    x = x + 0.05 * torch.randn(x.shape, generator=torch.Generator().manual_seed(3), dtype=F64)
    x[:, 9] = -0.3  # the right elbow bent backwards and the left pronation out of range
    x[:, 15] = 2.0
    cfg = UpperFitConfig(elbow_min_deg=0.0)
    view = torch.tensor([[0.0, 3000.0, 1400.0], [1500.0, 2500.0, 1600.0]], dtype=F64)
    obj = _Objective(pts.to(dtype), as_size_tensor(SIZES, dtype=dtype), model, cfg, view.to(dtype))
    return obj, x.to(dtype), truth.shoulder_q.repeat(3, 1, 1).to(dtype)


def test_rigid_jacobian_matches_forward_mode(model: JointLimitModel) -> None:
    obj, x, ref = _objective(model, F64)
    assoc = obj.associate(x, ref)
    r_rigid, J_rigid = obj.jacobian(x, ref, assoc, "rigid")
    r_ad, J_ad = obj.jacobian(x, ref, assoc, "forward_ad")
    for k in TERM_NAMES:
        assert r_rigid[k].shape == r_ad[k].shape and r_rigid[k].numel() > 0, k
        assert torch.allclose(r_rigid[k], r_ad[k], atol=1e-9, rtol=0), k
    scale = float(J_ad.abs().max())
    assert float((J_rigid - J_ad).abs().max()) < 1e-7 * scale


def test_prior_columns_match_forward_mode_inside_and_outside(model: JointLimitModel) -> None:
    """The priors' Jacobian (differentiated only where a residual can change) against
    forward-mode autograd through the whole objective, column by column: one shoulder outside
    the field and one inside, an elbow and a pronation out of range, the others in."""
    obj, x, ref = _objective(model, F64)
    g = torch.Generator().manual_seed(5)
    cand = torch.nn.functional.normalize(torch.randn(4000, 4, generator=g, dtype=F64), dim=-1)
    pen = model.penalty_residual(cand)
    ref = ref.clone()
    ref[:, 0] = cand[pen > 0.2][:3]  # right shoulders well outside
    ref[:, 1] = cand[pen == 0.0][:3]  # left shoulders inside
    assoc = obj.associate(x, ref)
    r, J = obj.jacobian(x, ref, assoc, "rigid")
    _, J_ad = obj.jacobian(x, ref, assoc, "forward_ad")
    assert bool((r["shoulder"][:, 0] > 0).all()) and bool((r["shoulder"][:, 1] == 0).all())
    assert bool((r["elbow"][:, 0] > 0).all()) and bool((r["pronation"][:, 1] > 0).all())
    n = sum(r[k].shape[-1] for k in ("data", "model_to_data"))
    prior, prior_ad = J[..., n:], J_ad[..., n:]
    assert prior.shape == prior_ad.shape == (3, 16, 6)
    assert float(prior_ad[:, :, 0].abs().max()) > 0.1  # the outside shoulder moves
    assert torch.allclose(prior, prior_ad, atol=1e-7, rtol=0)


@pytest.mark.parametrize("shared", [True, False])
def test_fast_rigid_rows_match_the_torch_expression(shared: bool) -> None:
    """The compiled rows ``twist_f · ((p − o_f) × g, g)`` against the same product in torch,
    with the points shared by the batch (the cloud) or per element (the samples)."""
    gen = torch.Generator().manual_seed(8)
    B, n = 3, 57
    p = 300.0 * torch.randn((n, 3) if shared else (B, n, 3), generator=gen, dtype=F64)
    g = torch.nn.functional.normalize(torch.randn(B, n, 3, generator=gen, dtype=F64), dim=-1)
    frame = torch.randint(0, 7, (B, n), generator=gen)
    origin = 200.0 * torch.randn(B, 7, 3, generator=gen, dtype=F64)
    twists = torch.randn(B, 16, 7, 6, generator=gen, dtype=F64)
    pb = p.expand(B, n, 3)
    o = origin[torch.arange(B)[:, None], frame]  # (B, n, 3)
    lever = torch.cat((torch.linalg.cross(pb - o, g, dim=-1), g), -1)
    tw = twists.permute(0, 2, 1, 3)[torch.arange(B)[:, None], frame]  # (B, n, 16, 6)
    want = (tw * lever[:, :, None, :]).sum(-1).transpose(1, 2)
    got = fast_rigid_rows(p, g, frame, origin, twists)
    assert got.shape == (B, 16, n) and got.dtype == F64
    assert torch.allclose(got, want, atol=1e-9, rtol=1e-12)


def test_rigid_jacobian_float32(model: JointLimitModel) -> None:
    obj, x, ref = _objective(model, torch.float32)
    assoc = obj.associate(x, ref)
    _, J = obj.jacobian(x, ref, assoc, "rigid")
    obj64, x64, ref64 = _objective(model, F64)
    _, J64 = obj64.jacobian(x64, ref64, obj64.associate(x64, ref64), "rigid")
    assert J.dtype == torch.float32
    assert float((J.double() - J64).abs().max()) < 1e-3 * float(J64.abs().max())


def test_rigid_samples_match_surface_samples(model: JointLimitModel) -> None:
    obj, _, _ = _objective(model, F64)
    a, b = (forward_upper_body(random_params(2, s), SIZES) for s in (20, 21))
    obj._samples(a)  # builds the templates at one pose
    s, n, part = obj._samples(b)  # ...and moves them to another
    ref = surface_samples(b, obj.cfg.model_samples_density, exposed=False)
    assert torch.equal(part, ref.part)
    assert torch.allclose(s, ref.points_mm, atol=1e-9, rtol=0)
    assert torch.allclose(n, ref.normals, atol=1e-12, rtol=0)


def test_fit_rigid_and_differences_agree(model: JointLimitModel) -> None:
    truth = random_params(1, 31)[0]
    ss = surface_samples(forward_upper_body(truth, SIZES), 8)
    pts = ss.points_mm[ss.exposed]
    x = pack_params(truth, truth.shoulder_q)
    x = x + 0.03 * torch.randn(16, generator=torch.Generator().manual_seed(4), dtype=F64)
    out = {}
    for method in ("rigid", "differences"):
        cfg = UpperFitConfig(jacobian=method, max_iter=40, use_limits=False)
        out[method] = fit_upper_body(pts, x, SIZES, None, cfg, reference_q=truth.shoulder_q)
    ja, jb = (out[m].pose.joints_mm[0] for m in ("rigid", "differences"))
    assert float((ja - jb).norm(dim=-1).max()) < 0.5
    assert math.isclose(
        float(out["rigid"].objective[0]), float(out["differences"].objective[0]), rel_tol=1e-3
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_compiled_kinematics_match_the_reference(seed: int) -> None:
    """``fast_pose`` gives ``unpack_params`` / ``forward_upper_body`` / ``part_shapes`` to
    1e-9 mm (angles 1e-12), shoulders off their references and thorax turns near zero alike."""
    p = random_params(5, seed)
    ref = p.shoulder_q
    x = pack_params(p, ref)
    x = x + 0.2 * torch.randn(x.shape, generator=torch.Generator().manual_seed(seed), dtype=F64)
    x[0, :3] = 1e-10  # the thorax rotation vector's small-angle branch
    sizes = as_size_tensor(SIZES)
    assert fast_pose_applies(x, sizes)
    params, pose, shapes = fast_pose(x, ref, sizes)
    want_p = unpack_params(x, ref)
    want = forward_upper_body(want_p, sizes)
    want_s = part_shapes(want)
    assert torch.allclose(params.shoulder_q, want_p.shoulder_q, atol=1e-12, rtol=0)
    for name in ("T_world_thorax", "R_world_upper", "R_world_fore", "R_world_hand"):
        assert torch.allclose(getattr(pose, name), getattr(want, name), atol=1e-12, rtol=0), name
    assert torch.allclose(pose.joints_mm, want.joints_mm, atol=1e-9, rtol=0)
    assert torch.allclose(pose.hand_mm, want.hand_mm, atol=1e-9, rtol=0)
    for name in ("torso_centre", "torso_R", "torso_axes", "cap_a", "cap_b", "cap_r", "hand_half"):
        got, exp = getattr(shapes, name), getattr(want_s, name)
        assert torch.allclose(got, exp.expand_as(got), atol=1e-9, rtol=0), name
    # where a derivative is wanted, or not float64 on the CPU, the reference serves
    assert not fast_pose_applies(x.float(), sizes.float())
    assert not fast_pose_applies(x, sizes.clone().requires_grad_(True))


@pytest.mark.parametrize("shoulders_off", [False, True])
def test_frame_twists_match_central_differences(shoulders_off: bool) -> None:
    """The closed-form velocities of the seven frames (thorax rotation vector through SO(3)'s
    left Jacobian, mirrored left arm) equal central differences of the kinematics, at the fit's
    linearisation point ``δ = 0`` and away from it."""
    p = random_params(3, 7)
    ref = p.shoulder_q
    x = pack_params(p, ref)
    if shoulders_off:
        x[:, [6, 7, 8, 11, 12, 13]] += 0.3
    params = unpack_params(x, ref)
    pose = forward_upper_body(params, SIZES)
    delta = x[:, 6:].reshape(3, 2, 5)[..., :3]
    got = frame_twists(params, pose, delta if shoulders_off else None)
    h = 1e-6
    steps = h * torch.eye(N_DOF, dtype=F64)
    R0, _ = part_frames(pose)

    def frames(xs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return part_frames(forward_upper_body(unpack_params(xs, ref[:, None]), SIZES))

    (Rp, op), (Rm, om) = frames(x[:, None] + steps), frames(x[:, None] - steps)
    W = (Rp - Rm) / (2 * h) @ R0[:, None].transpose(-1, -2)  # [ω]×
    omega = torch.stack((W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]), -1)
    want = torch.cat((omega, (op - om) / (2 * h)), -1)
    assert got.shape == (3, N_DOF, 7, 6)
    assert float((got - want).abs().max()) < 1e-6 * float(want.abs().max())
    # the compiled twists (the fit's float64 CPU path) are the closed form's to rounding
    fast = fast_twists(x, fast_pose(x, ref, as_size_tensor(SIZES))[1])
    assert float((fast - got).abs().max()) < 1e-12 * float(got.abs().max())
