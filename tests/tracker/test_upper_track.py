"""Tracking the upper body through a sequence of clouds: the thorax's first guess, the
whole-body search, the tracker's schedule and statuses (ok, no_data, lost), the fit's ``free``
mask, the objective's gradient in the body sizes, and the size calibration.

Every cloud is the model's own exposed surface at a known pose. ``surface_samples`` puts far
more samples per unit area on the arms' capsules than on the torso's ellipsoid, so the clouds
are drawn densely and thinned by the tracker's own voxel grid (:func:`prepare_points`): a
surface of even density, as a scan is, and the one the tracker fits. World frame: Z up, the
subject faces +Y, four cameras in front of it. The searches run with ``search_keep=2`` and 800
points, so the whole file takes about a minute on one core.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from armtrack.limits import JointLimitModel
from armtrack.limits.rotations import canonical_quaternion, compose_swing_twist
from armtrack.limits.synth import SyntheticSubject
from armtrack.tracker.fitting.upper_body import (
    UpperBodySizes,
    anthropometric_prior,
    as_size_tensor,
    size_index,
)
from armtrack.tracker.fitting.upper_calibrate import (
    CalibrationConfig,
    CalibrationResult,
    calibrate_sizes,
)
from armtrack.tracker.fitting.upper_fit import (
    TERM_NAMES,
    UpperFitConfig,
    evaluate_upper_body,
    fit_upper_body,
)
from armtrack.tracker.fitting.upper_kinematics import (
    JOINT_NAMES,
    UpperBodyParams,
    forward_upper_body,
)
from armtrack.tracker.fitting.upper_surface import surface_samples
from armtrack.tracker.fitting.upper_track import (
    UpperBodyTracker,
    UpperFramePose,
    UpperTrackConfig,
    prepare_points,
    search_upper_body,
    thorax_from_cloud,
    track_upper_clouds,
)

F64 = torch.float64
SIZES = UpperBodySizes()
IJ = np.array([50.0, 100.0, 1300.0])
#: Four camera centres in front of the body (+Y side), around IJ.
CAMERAS = IJ + np.array(
    [
        [600.0, 2500.0, 300.0],
        [-600.0, 2500.0, 300.0],
        [600.0, 2500.0, -300.0],
        [-600.0, 2500.0, -300.0],
    ]
)
#: A thorax facing +Y: columns X (forward) = world +Y, Y (up) = world +Z, Z (right) = world +X.
FACING_Y = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
NO_LIMITS = UpperFitConfig(use_limits=False)
#: The search's small settings; the fit without priors (no model needed).
QUICK = UpperTrackConfig(fit=NO_LIMITS, search_keep=2, max_points=800)


@pytest.fixture(scope="module")
def model() -> JointLimitModel:
    """A quick right-shoulder model of the default synthetic subject (seconds)."""
    q = SyntheticSubject().sample_valid(3000, torch.Generator().manual_seed(0))
    return JointLimitModel.fit(q, {"guided": {"steps": 60, "refine_rounds": 0}})


def thorax_rotation(yaw_deg: float) -> np.ndarray:
    """``R_world_thorax`` of a thorax facing +Y turned by ``yaw_deg`` about the world's Z."""
    return Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix() @ FACING_Y


def pose_params(
    yaw_deg: float,
    ij_mm: np.ndarray,
    elevation_deg: tuple[float, float],
    plane_deg: tuple[float, float],
    twist_deg: tuple[float, float],
    flexion_deg: tuple[float, float],
    pronation_deg: tuple[float, float] = (0.0, 0.0),
) -> UpperBodyParams:
    """Parameters (float64, batch ``()``) from a thorax yaw, IJ and per-arm swing–twist angles
    (right, left; :func:`compose_swing_twist`), elbow flexions and pronations in degrees."""

    def t(v: object) -> torch.Tensor:
        return torch.tensor(v, dtype=F64)

    return UpperBodyParams(
        t(Rotation.from_matrix(thorax_rotation(yaw_deg)).as_rotvec()),
        t(ij_mm),
        compose_swing_twist(t(elevation_deg), t(plane_deg), t(twist_deg)),
        torch.deg2rad(t(flexion_deg)),
        torch.deg2rad(t(pronation_deg)),
    )


def model_cloud(
    p: UpperBodyParams,
    sizes: UpperBodySizes = SIZES,
    n: int = 1000,
    seed: int = 0,
    noise_mm: float = 2.0,
) -> np.ndarray:
    """The exposed surface of the body at ``p``: dense samples thinned by a 25 mm voxel grid to
    an even density, at most ``n`` of them, with Gaussian noise; ``(M, 3)`` float64 world mm."""
    ss = surface_samples(forward_upper_body(p, sizes), 20)
    dense = ss.points_mm[ss.exposed].numpy()
    pts = prepare_points(dense, UpperTrackConfig(max_points=n, seed=seed), 0)
    return pts + noise_mm * np.random.default_rng(seed).standard_normal(pts.shape)


def joint_errors(
    joints_mm: object, p: UpperBodyParams, sizes: UpperBodySizes = SIZES
) -> np.ndarray:
    """Per-joint distances ``(6,)`` mm between ``joints_mm`` and the joints of ``p``."""
    truth = forward_upper_body(p, sizes).joints_mm
    return torch.linalg.vector_norm(torch.as_tensor(joints_mm, dtype=F64) - truth, dim=-1).numpy()


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two vectors, degrees."""
    c = float(a @ b) / float(np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(min(max(c, -1.0), 1.0)))


def rotation_angle_deg(rv_a: torch.Tensor, rv_b: torch.Tensor) -> float:
    """Angle of the relative rotation between two rotation vectors, degrees."""
    ra = Rotation.from_rotvec(rv_a.detach().numpy())
    rb = Rotation.from_rotvec(rv_b.detach().numpy())
    return math.degrees((ra.inv() * rb).magnitude())


#: Arms raised into distinct poses with the elbows bent 40° and 90° (right, left).
RAISED = ((45.0, 70.0), (0.0, 90.0), (0.0, 30.0), (40.0, 90.0))


# ----------------------------------------------------------------------------- prepare_points


def test_prepare_points_drops_non_finite_rows_and_draws_per_frame() -> None:
    """Non-finite rows go, at most ``max_points`` are kept, and the draw is a function of the
    (seed, frame) pair: the same frame gives the same points, another frame other points."""
    rng = np.random.default_rng(0)
    pts = rng.uniform(-500.0, 500.0, (3000, 3))
    pts[::10, 1] = np.nan
    pts[5, 2] = np.inf
    cfg = UpperTrackConfig(voxel_mm=0.0, max_points=500)
    a = prepare_points(pts, cfg, 3)
    assert a.shape == (500, 3) and np.isfinite(a).all()
    assert np.array_equal(a, prepare_points(pts, cfg, 3))
    assert not np.array_equal(a, prepare_points(pts, cfg, 4))
    finite = pts[np.isfinite(pts).all(axis=1)]
    assert np.array_equal(prepare_points(finite[:200], cfg, 0), finite[:200])  # below the cap
    # the grid keeps one point (the centroid) per occupied voxel: 250 mm voxels over a 1 m cube
    grid = prepare_points(finite, UpperTrackConfig(voxel_mm=250.0, max_points=5000), 0)
    assert 4**3 < len(grid) <= 5**3


# ---------------------------------------------------------------------------- thorax_from_cloud


@pytest.mark.parametrize(
    "arms",
    [
        ((5.0, 5.0), (0.0, 0.0), (0.0, 0.0), (10.0, 10.0)),  # hanging
        ((25.0, 30.0), (0.0, 0.0), (0.0, 0.0), (30.0, 20.0)),  # moderately raised
    ],
    ids=["hanging", "raised"],
)
def test_thorax_from_cloud_finds_ij_and_facing(arms: tuple) -> None:
    """On a body facing +Y turned 15° about Z, the guess puts IJ within 40 mm and the thorax's
    X axis within 10° of the truth (an estimate that ignored the yaw would be 15° off); the
    frame is a proper rotation with Y up; ``flip`` reverses X, and so do cameras behind."""
    yaw = 15.0
    truth = thorax_rotation(yaw)
    pts = model_cloud(pose_params(yaw, IJ, *arms))
    R, ij = thorax_from_cloud(pts, SIZES, CAMERAS)
    assert R.shape == (3, 3) and ij.shape == (3,)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[:, 1], [0.0, 0.0, 1.0])
    assert np.linalg.norm(ij - IJ) < 40.0, ij - IJ
    assert angle_deg(R[:, 0], truth[:, 0]) < 10.0
    R_flip, _ = thorax_from_cloud(pts, SIZES, CAMERAS, flip=True)
    assert np.allclose(R_flip[:, 0], -R[:, 0])
    behind = 2.0 * IJ - CAMERAS  # the cameras mirrored through IJ: on the -Y side
    R_behind, _ = thorax_from_cloud(pts, SIZES, behind)
    assert np.allclose(R_behind[:, 0], -R[:, 0])


# ---------------------------------------------------------------------------- search_upper_body


@pytest.mark.parametrize("use_limits", [False, True])
def test_search_recovers_raised_arms(model: JointLimitModel, use_limits: bool) -> None:
    """The whole-body search, with no start at all, recovers the six joints of raised, bent arms
    (mean error under 15 mm; the thorax guess with hanging arms is over 100 mm off), with the
    priors off (no model) and on; the refined pairs come sorted by objective."""
    p = pose_params(15.0, IJ, *RAISED)
    cfg = dataclasses.replace(QUICK, fit=UpperFitConfig(use_limits=use_limits))
    pts = torch.as_tensor(prepare_points(model_cloud(p), cfg, 0))
    limits = model if use_limits else None
    res = search_upper_body(
        pts, as_size_tensor(SIZES), limits, cfg, viewpoints_mm=torch.as_tensor(CAMERAS)
    )
    assert res.objective.shape == (cfg.search_keep**2,)
    assert bool((res.objective[1:] >= res.objective[:-1]).all())
    err = joint_errors(res.pose.joints_mm[0], p)
    assert err.mean() < 15.0 and err.max() < 30.0, err
    if use_limits:
        assert float(res.terms["elbow"][0]) == 0.0  # the truth's flexions are inside the range
    else:
        assert all(float(res.terms[k][0]) == 0.0 for k in ("shoulder", "elbow", "pronation"))
    # the search did the work: its own thorax guess with neutral arms is far from the truth
    R, ij = thorax_from_cloud(pts.numpy(), SIZES, CAMERAS)
    neutral = UpperBodyParams.neutral()
    guess = dataclasses.replace(
        neutral,
        thorax_rotvec=torch.as_tensor(Rotation.from_matrix(R).as_rotvec()),
        thorax_translation_mm=torch.as_tensor(ij),
    )
    assert joint_errors(forward_upper_body(guess, SIZES).joints_mm, p).mean() > 100.0


# ------------------------------------------------------------------------------ the tracker


def sequence_params(k: int) -> UpperBodyParams:
    """Frame ``k`` of a smoothly moving body: the thorax turns and drifts, both arms move."""
    return pose_params(
        15.0 + 3.0 * k,
        IJ + np.array([10.0, -5.0, 3.0]) * k,
        (45.0 + 8.0 * k, 70.0 - 6.0 * k),
        (5.0 * k, 90.0 - 5.0 * k),
        (0.0, 30.0),
        (40.0 + 10.0 * k, 90.0 - 8.0 * k),
    )


@dataclass
class TrackedSequence:
    """Clouds of a tracked sequence, their true poses, the records and the tracker after it."""

    clouds: list[tuple[int, np.ndarray]]
    truth: list[UpperBodyParams]
    records: list[UpperFramePose]
    tracker: UpperBodyTracker


@pytest.fixture(scope="module")
def sequence(model: JointLimitModel) -> TrackedSequence:
    """Four frames tracked by hand with the priors off and a model given (``limit_field`` is
    reported); the tracker's state after the last frame is kept for the other tests to copy."""
    truth = [sequence_params(k) for k in range(4)]
    clouds = [(k, model_cloud(p, seed=k)) for k, p in enumerate(truth)]
    tracker = UpperBodyTracker(SIZES, QUICK, model, viewpoints_mm=CAMERAS)
    records = [tracker.step(f, pts) for f, pts in clouds]
    return TrackedSequence(clouds, truth, records, tracker)


def test_tracker_searches_first_then_warm_starts(sequence: TrackedSequence) -> None:
    """The first frame is searched (``keep²`` starts), the others warm-started from the last
    frame; every frame is ``ok``, explains its points and puts every joint within 15 mm."""
    recs = sequence.records
    assert [r.frame for r in recs] == [0, 1, 2, 3]
    assert [r.init for r in recs] == ["search", "warm", "warm", "warm"]
    assert [r.status for r in recs] == ["ok"] * 4
    assert recs[0].starts == QUICK.search_keep**2
    for r, p in zip(recs, sequence.truth, strict=True):
        err = joint_errors(r.joints_mm, p)
        assert err.max() < 15.0, (r.frame, err)
        assert r.unexplained <= QUICK.lost_fraction
        assert 0 < r.n_points <= QUICK.max_points and r.iterations >= 1
        assert set(r.terms) == set(TERM_NAMES)
        assert math.isclose(r.objective, sum(r.terms.values()))
        assert all(r.terms[k] == 0.0 for k in ("shoulder", "elbow", "pronation"))
        assert all(math.isfinite(v) for v in r.limit_field)  # a model given: reported


def test_track_upper_clouds_matches_stepping_by_hand(
    sequence: TrackedSequence, model: JointLimitModel
) -> None:
    """:func:`track_upper_clouds` is the tracker stepped frame by frame: the same poses, in
    order, each also passed to ``on_frame``."""
    seen: list[UpperFramePose] = []
    out = track_upper_clouds(
        sequence.clouds, SIZES, QUICK, model, viewpoints_mm=CAMERAS, on_frame=seen.append
    )
    assert seen == out
    assert len(out) == len(sequence.records)
    for a, b in zip(out, sequence.records, strict=True):
        assert (a.frame, a.status, a.init) == (b.frame, b.status, b.init)
        assert a.joints_mm == b.joints_mm
        assert a.thorax_rotvec_rad == b.thorax_rotvec_rad
        assert a.shoulder_quaternion_wxyz == b.shoulder_quaternion_wxyz


def test_frame_pose_to_dict_and_params_round_trip(sequence: TrackedSequence) -> None:
    """``to_dict`` is JSON (strictly: no NaN with a model given) with the joints by name, and
    ``params`` rebuilds the frame's fields: posing them gives the reported joints."""
    rec = sequence.records[1]
    d = json.loads(json.dumps(rec.to_dict(), allow_nan=False))
    assert set(d) == {f.name for f in dataclasses.fields(UpperFramePose)}
    assert list(d["joints_mm"]) == list(JOINT_NAMES)
    assert d["joints_mm"]["left_wrist"] == list(rec.joints_mm[5])
    assert d["shoulder_quaternion_wxyz"] == [list(q) for q in rec.shoulder_quaternion_wxyz]
    assert (d["status"], d["init"], d["frame"]) == ("ok", "warm", 1)
    p = rec.params
    assert p.batch_shape == () and p.thorax_rotvec.dtype == F64
    assert tuple(p.thorax_rotvec.tolist()) == rec.thorax_rotvec_rad
    assert tuple(p.thorax_translation_mm.tolist()) == rec.thorax_translation_mm
    assert tuple(map(tuple, p.shoulder_q.tolist())) == rec.shoulder_quaternion_wxyz
    assert np.allclose(np.degrees(p.elbow_rad.numpy()), rec.elbow_flexion_deg, rtol=0, atol=1e-12)
    assert np.allclose(np.degrees(p.pronation_rad.numpy()), rec.pronation_deg, rtol=0, atol=1e-12)
    joints = forward_upper_body(p, SIZES).joints_mm
    assert torch.allclose(joints, torch.tensor(rec.joints_mm, dtype=F64), atol=1e-9)


def test_no_data_is_nan_before_a_fit_and_carries_after(sequence: TrackedSequence) -> None:
    """Too few points (none, all NaN, fewer than ``min_points``) never raise: before any fitted
    frame the pose is NaN, after one the last pose is carried unchanged; the next good frame is
    searched afresh and fitted."""
    fresh = UpperBodyTracker(SIZES, QUICK, viewpoints_mm=CAMERAS)
    good = sequence.clouds[-1][1]
    for frame, pts in enumerate(
        (np.zeros((0, 3)), np.full((500, 3), np.nan), good[: QUICK.min_points - 1])
    ):
        rec = fresh.step(frame, pts)
        assert (rec.status, rec.init) == ("no_data", "carry")
        assert rec.n_points < QUICK.min_points and rec.starts == 0
        assert np.isnan(rec.joints_mm).all() and np.isnan(rec.thorax_translation_mm).all()
        assert math.isnan(rec.objective) and rec.terms == {}
        json.dumps(rec.to_dict())
    assert fresh.last is None

    tracker = copy.deepcopy(sequence.tracker)
    last = sequence.records[-1]
    carried = tracker.step(4, good[:50])
    assert (carried.status, carried.init) == ("no_data", "carry")
    assert carried.n_points <= 50
    assert carried.joints_mm == last.joints_mm
    assert carried.thorax_rotvec_rad == last.thorax_rotvec_rad
    assert carried.elbow_flexion_deg == last.elbow_flexion_deg
    nxt = tracker.step(5, good)
    assert (nxt.status, nxt.init) == ("ok", "search")
    assert joint_errors(nxt.joints_mm, sequence.truth[-1]).max() < 15.0


def _box() -> np.ndarray:
    """A filled 600 mm box of points 1.5 m behind the body, with a few NaN rows."""
    pts = (
        IJ
        + np.array([0.0, -1500.0, -300.0])
        + np.random.default_rng(1).uniform(-300, 300, (1000, 3))
    )
    pts[::100] = np.nan
    return pts


def _wall() -> np.ndarray:
    """A flat 1.4 m square wall of points 1.2 m behind the body."""
    u, v = np.meshgrid(np.linspace(-700.0, 700.0, 40), np.linspace(-700.0, 700.0, 40))
    return np.stack(
        [IJ[0] + u.ravel(), np.full(u.size, IJ[1] - 1200.0), IJ[2] - 300.0 + v.ravel()], 1
    )


@pytest.mark.parametrize("scene", [_box, _wall], ids=["box", "wall"])
def test_cloud_the_body_cannot_explain_is_lost(
    sequence: TrackedSequence, scene: Callable[[], np.ndarray]
) -> None:
    """After a good frame, a cloud no body pose explains (a filled box, a flat wall, away from
    the body) is ``lost``: the warm fit and the fresh search both leave more than
    ``lost_fraction`` of the points unexplained; the pose stays finite, nothing raises, and the
    next good frame is searched again and fitted."""
    tracker = copy.deepcopy(sequence.tracker)
    rec = tracker.step(4, scene())
    assert rec.status == "lost"
    assert rec.unexplained > QUICK.lost_fraction
    assert np.isfinite(rec.joints_mm).all() and math.isfinite(rec.objective)
    assert tracker.need_search
    good_frame, good = sequence.clouds[-1]
    nxt = tracker.step(5, good)
    assert (nxt.status, nxt.init) == ("ok", "search")
    assert joint_errors(nxt.joints_mm, sequence.truth[good_frame]).max() < 15.0


def test_tracker_needs_limits_with_use_limits() -> None:
    """With the priors on (the default) a tracker without a model is refused, and the message
    names both fixes; so are :func:`track_upper_clouds` and :func:`calibrate_sizes`."""
    cfg = UpperTrackConfig()
    assert cfg.fit.use_limits
    with pytest.raises(ValueError, match=r"limits=.*fit\.use_limits=False"):
        UpperBodyTracker(SIZES, cfg, None)
    with pytest.raises(ValueError, match=r"fit\.use_limits=False"):
        track_upper_clouds([], SIZES, cfg)
    with pytest.raises(ValueError, match=r"fit\.use_limits=False"):
        calibrate_sizes([(0, np.zeros((0, 3)))], cfg)
    UpperBodyTracker(SIZES, QUICK, None)  # without the priors no model is needed


# ---------------------------------------------------------------------- fit_upper_body(free=)


def test_fit_with_free_thorax_keeps_the_arms_exactly() -> None:
    """``free`` with only the six thorax entries: the ten arm parameters stay exactly at their
    start (bit for bit), while the thorax, started 35 mm and 6° off, moves onto the truth; the
    same start fitted without the mask moves the arms (the mask is what holds them). A mask of
    all True is the default; a mask of the wrong shape is refused."""
    p = pose_params(15.0, IJ, *RAISED)
    pts = torch.as_tensor(model_cloud(p))
    start = dataclasses.replace(
        p,
        thorax_rotvec=p.thorax_rotvec + torch.tensor([0.08, -0.1, 0.06], dtype=F64),
        thorax_translation_mm=p.thorax_translation_mm
        + torch.tensor([25.0, -20.0, 15.0], dtype=F64),
    )
    t0 = float(torch.linalg.vector_norm(start.thorax_translation_mm - p.thorax_translation_mm))
    a0 = rotation_angle_deg(start.thorax_rotvec, p.thorax_rotvec)
    assert t0 > 30.0 and a0 > 5.0
    free = torch.tensor([True] * 6 + [False] * 10)
    res = fit_upper_body(pts, start, SIZES, None, NO_LIMITS, free=free)
    assert res.status[0] == "converged"
    assert torch.equal(res.params.elbow_rad[0], start.elbow_rad)
    assert torch.equal(res.params.pronation_rad[0], start.pronation_rad)
    q0 = canonical_quaternion(
        start.shoulder_q / torch.linalg.vector_norm(start.shoulder_q, dim=-1, keepdim=True)
    )
    assert torch.equal(res.params.shoulder_q[0], q0)
    t1 = float(
        torch.linalg.vector_norm(res.params.thorax_translation_mm[0] - p.thorax_translation_mm)
    )
    a1 = rotation_angle_deg(res.params.thorax_rotvec[0], p.thorax_rotvec)
    assert t1 < 3.0 and a1 < 1.0, (t1, a1)

    short = UpperFitConfig(use_limits=False, max_iter=3)
    unmasked = fit_upper_body(pts, start, SIZES, None, short)
    assert not torch.equal(unmasked.params.elbow_rad[0], start.elbow_rad)
    all_free = fit_upper_body(pts, start, SIZES, None, short, free=torch.ones(16, dtype=torch.bool))
    assert torch.equal(all_free.pose.joints_mm, unmasked.pose.joints_mm)

    for bad in (free[:15], free.expand(2, 16), torch.ones(17, dtype=torch.bool)):
        with pytest.raises(ValueError, match=r"free: expected shape \(16,\)"):
            fit_upper_body(pts, start, SIZES, None, NO_LIMITS, free=bad)


# ------------------------------------------------------------------ evaluate_upper_body(sizes)


@pytest.mark.parametrize("model_to_data_weight", [0.0, 0.5], ids=["data_only", "both_terms"])
def test_evaluate_gradient_in_sizes_matches_finite_differences(model_to_data_weight: float) -> None:
    """The objective's gradient in a size vector (autograd, float64) matches central
    differences on four sizes, with the data term alone and with the model → data term (whose
    nearest-neighbour pairs are found again at every evaluation: the step is small enough that
    none changes). The data came from a body with a shorter upper arm, so the gradient in that
    length is positive."""
    p = pose_params(15.0, IJ, *RAISED)
    short = dataclasses.replace(SIZES, upper_arm_length_mm=280.0, forearm_length_mm=235.0)
    pts = torch.as_tensor(model_cloud(p, short, n=600))
    cfg = UpperFitConfig(use_limits=False, model_to_data_weight=model_to_data_weight)
    view = torch.as_tensor(CAMERAS)
    base = as_size_tensor(SIZES)

    def total(s: torch.Tensor) -> torch.Tensor:
        terms = evaluate_upper_body(pts, p[None], s, None, cfg, viewpoints_mm=view)
        assert set(terms) == set(TERM_NAMES) and all(v.shape == (1,) for v in terms.values())
        return sum(terms.values())[0]

    s = base.clone().requires_grad_(True)
    total(s).backward()
    assert s.grad is not None
    names = ("upper_arm_length_mm", "forearm_length_mm", "torso_semi_axes_mm.y", "hand_width_mm")
    h = 1e-4
    for name in names:
        i = size_index(name)
        e = torch.zeros_like(base)
        e[i] = h
        with torch.no_grad():
            fd = float(total(base + e) - total(base - e)) / (2.0 * h)
        g = float(s.grad[i])
        assert g != 0.0, name
        assert math.isclose(g, fd, rel_tol=1e-4, abs_tol=1e-10), (name, g, fd)
    assert float(s.grad[size_index("upper_arm_length_mm")]) > 0.0


# ------------------------------------------------------------------------------- calibrate_sizes

#: The calibration's subject: arms shorter than the prior's mean (~325 and ~255 mm at 1750 mm).
SHORT_ARMS = dataclasses.replace(SIZES, upper_arm_length_mm=280.0, forearm_length_mm=235.0)


def calibration_params(k: int) -> UpperBodyParams:
    """Calibration frame ``k``: the arms move and the elbows flex differently in each frame."""
    return pose_params(
        15.0 + 3.0 * k,
        IJ + np.array([10.0, -5.0, 3.0]) * k,
        (45.0 + 8.0 * k, 70.0 - 6.0 * k),
        (5.0 * k, 90.0 - 5.0 * k),
        (0.0, 30.0),
        (40.0 + 25.0 * k, 100.0 - 20.0 * k),
    )


@pytest.fixture(scope="module")
def calibration() -> CalibrationResult:
    """Sizes calibrated on four frames of the short-armed body, two rounds, priors off."""
    clouds = [(k, model_cloud(calibration_params(k), SHORT_ARMS, seed=k)) for k in range(4)]
    cfg = CalibrationConfig(frames=4, stride=1, rounds=2)
    return calibrate_sizes(clouds, QUICK, cfg, viewpoints_mm=CAMERAS)


def test_calibration_moves_arm_lengths_toward_the_truth(calibration: CalibrationResult) -> None:
    """Starting from the prior's mean, both arm lengths move toward the short-armed truth and end
    closer to it than the prior (without overshooting it by more than 6 %), the sizes moved are
    reported as observed, the second round lowers the data terms further, every frame is fitted,
    and the result's dict is strict JSON."""
    prior = anthropometric_prior(CalibrationConfig().stature_mm)
    for name in ("upper_arm_length_mm", "forearm_length_mm"):
        truth = getattr(SHORT_ARMS, name)
        start = float(prior.mean[size_index(name)])
        assert getattr(calibration.prior_sizes, name) == pytest.approx(start)
        est = getattr(calibration.sizes, name)
        assert abs(est - truth) < abs(start - truth), (name, est, start, truth)
        assert 0.94 * truth < est < start, (name, est)
        assert name in calibration.observed
    assert calibration.frames == (0, 1, 2, 3)
    assert len(calibration.history) == 2
    assert calibration.history[1]["data"] < calibration.history[0]["data"]
    assert [p.status for p in calibration.poses] == ["ok"] * 4
    d = json.loads(json.dumps(calibration.to_dict(), allow_nan=False))
    assert d["sizes"]["upper_arm_length_mm"] == calibration.sizes.upper_arm_length_mm
    assert d["frames"] == [0, 1, 2, 3] and len(d["unexplained"]) == 4


def test_calibration_arm_lengths_within_six_percent(calibration: CalibrationResult) -> None:
    """Both arm lengths within 6 % of the truth after two rounds of the joint (sizes and poses)
    optimisation (alternating size and pose steps converges too slowly to pass this)."""
    assert calibration.sizes.upper_arm_length_mm == pytest.approx(280.0, rel=0.06)
    assert calibration.sizes.forearm_length_mm == pytest.approx(235.0, rel=0.06)


def test_calibrate_without_clouds_is_refused() -> None:
    """No clouds: a ValueError saying so (before any tracking)."""
    with pytest.raises(ValueError, match="at least one cloud"):
        calibrate_sizes([], QUICK, CalibrationConfig(frames=4, stride=1, rounds=2))
