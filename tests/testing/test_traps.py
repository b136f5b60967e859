"""The twist trap of :mod:`armtrack.testing.traps`: a valid motion whose twist cannot be seen
while the arm is straight; its clouds (seeded, noisy as asked, on the true surface) and its
scene (the same motion rendered as images, on two tiny frames)."""

from __future__ import annotations

import dataclasses
import doctest
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import armtrack.testing
from armtrack.limits.rotations import decompose_swing_twist, geodesic_angle
from armtrack.limits.synth import SyntheticSubject
from armtrack.testing import (
    DEFAULT_CAMERAS_MM,
    TwistTrap,
    trap_clouds,
    trap_scene_mapping,
    twist_trap,
)
from armtrack.tracker.fitting.upper_kinematics import forward_upper_body
from armtrack.tracker.fitting.upper_metrics import OBSERVABLE_FLEXION_DEG
from armtrack.tracker.fitting.upper_surface import surface_distance

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def trap() -> TwistTrap:
    return twist_trap(elevation_deg=40, straight_twist_deg=120)


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize(("elevation", "plane", "twist"), [(40, 45, 120), (70, 0, 100)])
def test_trap_truth_is_valid_under_the_subject_limits(
    side: str, elevation: float, plane: float, twist: float
) -> None:
    """Every frame of both arms is inside the default synthetic subject's range (``contains``),
    the trapped arm keeps its swing, twists by exactly ``straight_twist_deg`` while straight
    (elbow 0°) and then bends to ``flex_to_deg``, ending observable; the truth track is the
    parameters posed."""
    trap = twist_trap(elevation, plane, twist, side=side, frames=10)
    i = trap.side_index
    q = trap.params.shoulder_q
    assert bool(SyntheticSubject().contains(q).all())
    el, pl, tw = decompose_swing_twist(q[:, i])
    assert torch.allclose(el, torch.tensor(float(elevation), dtype=torch.float64), atol=1e-9)
    assert torch.allclose(pl, torch.tensor(float(plane), dtype=torch.float64), atol=1e-9)
    s = list(trap.straight_frames)
    assert s == [0, 1, 2, 3, 4] and trap.flex_frames == (5, 6, 7, 8, 9)
    assert float(tw[s[-1]] - tw[s[0]]) == pytest.approx(twist, abs=1e-9)
    assert float(tw[-1]) == pytest.approx(trap.twist_end_deg, abs=1e-9)
    flex = np.degrees(trap.truth.elbow_rad[:, i])
    assert np.allclose(flex[s], 0.0)
    assert np.all(np.diff(flex[trap.flex_frames[0] - 1 :]) > 0)
    assert flex[-1] == pytest.approx(trap.flex_to_deg) and flex[-1] > OBSERVABLE_FLEXION_DEG
    pose = forward_upper_body(trap.params, trap.sizes)
    assert np.allclose(trap.truth.joints_mm, pose.joints_mm.numpy())
    assert trap.truth.n_frames == trap.n_frames == 10
    assert "120" in twist_trap().describe() and side in trap.describe()


@pytest.mark.parametrize("side", ["right", "left"])
def test_trap_twist_is_unobservable_while_straight(trap: TwistTrap, side: str) -> None:
    """During the straight phase the upper arm turns by 120° about its own axis, yet the
    trapped arm's elbow, wrist, hand centre and hand frame stay put in the world (to 1e-9):
    nothing the cameras see moves. The first bent frame already differs from the straight one
    (the twist shows)."""
    trap = twist_trap(elevation_deg=40, straight_twist_deg=120, side=side)
    i = trap.side_index
    pose = forward_upper_body(trap.params, trap.sizes)
    s = list(trap.straight_frames)
    turn = geodesic_angle(trap.params.shoulder_q[s[0], i], trap.params.shoulder_q[s[-1], i])
    assert math.degrees(float(turn)) == pytest.approx(120.0, abs=1e-6)
    for field in ("elbow_mm", "wrist_mm", "hand_mm"):
        x = getattr(pose, field)[s, i]
        assert float((x - x[0]).abs().max()) < 1e-9, field
    R = pose.R_world_hand[s, i]
    assert float((R - R[0]).abs().max()) < 1e-9
    assert float((pose.R_world_upper[s[-1], i] - pose.R_world_upper[s[0], i]).abs().max()) > 0.5
    bent = trap.flex_frames[0]
    assert float((pose.hand_mm[bent, i] - pose.hand_mm[s[-1], i]).norm()) > 20.0


def test_trap_seed_moves_the_surroundings_only() -> None:
    """Another seed moves the thorax and the control arm, not the trapped arm's motion; the
    same seed gives the same trap."""
    a, b, c = twist_trap(seed=0), twist_trap(seed=0), twist_trap(seed=1)
    assert torch.equal(a.params.shoulder_q, b.params.shoulder_q)
    assert np.array_equal(a.truth.joints_mm, b.truth.joints_mm)
    assert torch.equal(a.params.shoulder_q[:, 0], c.params.shoulder_q[:, 0])
    assert not torch.equal(a.params.shoulder_q[:, 1], c.params.shoulder_q[:, 1])
    assert not torch.equal(a.params.thorax_rotvec, c.params.thorax_rotvec)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"straight_twist_deg": 170.0, "elevation_deg": 150.0}, r"leaves the subject's range"),
        ({"twist_start_deg": 60.0}, r"lower straight_twist_deg"),
        ({"flex_to_deg": 20.0}, r"flex_to_deg: expected .* \[30, 150\]"),
        ({"frames": 3}, r"frames: expected an integer of at least 4"),
        ({"frames": 6, "n_straight": 5}, r"n_straight: expected an integer in \[2, 4\]"),
        ({"side": "middle"}, r"side: expected one of \('right', 'left'\)"),
        ({"straight_twist_deg": math.nan}, r"straight_twist_deg: expected a twist"),
    ],
)
def test_trap_refuses_bad_values(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        twist_trap(**kwargs)


def test_trap_outside_the_range_on_request() -> None:
    """``check_limits=False`` builds a trap the subject's range does not contain."""
    trap = twist_trap(twist_start_deg=60.0, check_limits=False)
    assert not bool(SyntheticSubject().contains(trap.params.shoulder_q[:, 0]).all())


# ------------------------------------------------------------------------------------ clouds


def test_clouds_are_seeded(trap: TwistTrap) -> None:
    """The same seed gives the same clouds, another seed other clouds; one cloud per frame, in
    order, at most ``n_points`` finite float64 points."""
    a = trap_clouds(trap, seed=3, n_points=400)
    b = trap_clouds(trap, seed=3, n_points=400)
    c = trap_clouds(trap, seed=4, n_points=400)
    assert [f for f, _ in a] == list(trap.frames)
    for (_, pa), (_, pb), (_, pc) in zip(a, b, c, strict=True):
        assert pa.dtype == np.float64 and pa.ndim == 2 and pa.shape[1] == 3
        assert 300 <= len(pa) <= 400 and np.isfinite(pa).all()
        assert np.array_equal(pa, pb)
        assert not np.array_equal(pa, pc)


def test_clouds_have_the_noise_asked_and_lie_on_the_true_surface(trap: TwistTrap) -> None:
    """Without noise the points lie on the true body's surface (voxel centroids: the median
    within 0.5 mm, 98 % within 5 mm, none beyond 15 mm: a voxel across two nearby surfaces puts
    its centroid between them); with ``noise_mm=3`` they are the same points moved by isotropic
    Gaussian noise of 3 mm per coordinate (sample standard deviation within 5 %, mean near 0)."""
    clean = trap_clouds(trap, noise_mm=0.0, n_points=600)
    noisy = trap_clouds(trap, noise_mm=3.0, n_points=600)
    pose = forward_upper_body(trap.params, trap.sizes)
    diffs = []
    for k, ((_, pc), (_, pn)) in enumerate(zip(clean, noisy, strict=True)):
        d = surface_distance(torch.as_tensor(pc), pose[k]).abs().numpy()
        assert np.median(d) < 0.5 and np.quantile(d, 0.98) < 5.0 and d.max() < 15.0, k
        diffs.append(pn - pc)
    e = np.concatenate(diffs)
    assert np.std(e, axis=0) == pytest.approx([3.0] * 3, rel=0.05)
    assert np.abs(e.mean(axis=0)).max() < 0.1


def test_clouds_show_what_the_cameras_see(trap: TwistTrap) -> None:
    """Only surface facing a camera is drawn: with the default cameras (in front, +Y) the
    chest's front is in the cloud and its back is not; cameras behind the subject see the back."""
    ij = trap.truth.T_world_thorax[0, :3, 3]
    forward = trap.truth.T_world_thorax[0, :3, 0]  # thorax X in the world

    def chest_sides(cams: np.ndarray | None) -> tuple[int, int]:
        _, pts = trap_clouds(trap, noise_mm=0.0, cameras_mm=cams)[0]
        rel = pts - ij
        lateral = rel @ trap.truth.T_world_thorax[0, :3, 2]  # thorax Z (right) in the world
        band = (np.abs(rel[:, 2] + 250.0) < 100.0) & (np.abs(lateral) < 80.0)  # chest, no arms
        depth = rel[band] @ forward
        return int((depth > 20.0).sum()), int((depth < -120.0).sum())

    front, back = chest_sides(None)
    assert front > 20 and back == 0
    behind = 2.0 * ij - np.asarray(DEFAULT_CAMERAS_MM)  # mirrored through IJ
    front_b, back_b = chest_sides(behind)
    assert back_b > 20 and front_b == 0


def test_default_cameras_are_the_default_rigs() -> None:
    """The trap's cameras are the centres of ``configs/rigs/default.yaml`` (and ``tiny.yaml``),
    the rig :func:`trap_scene_mapping` renders with."""
    from armtrack.tracker.sensing.cameras import load_rig

    for name in ("default", "tiny"):
        rig = load_rig(REPO / "configs" / "rigs" / f"{name}.yaml")
        centres = np.stack([c.center_mm for c in rig.cameras])
        assert np.allclose(centres, DEFAULT_CAMERAS_MM, atol=0.05), name


# ------------------------------------------------------------------------------------- scene


def test_scene_mapping_renders_the_same_motion(trap: TwistTrap, tmp_path: Path) -> None:
    """The mapping validates as an upper-body scene whose pose is the trap's at every frame
    (shoulders, elbows, pronations, thorax to 1e-9); two frames render at 160 × 120 (the tiny
    rig, about a second) into a scene folder whose truth puts the joints where the trap does."""
    from armtrack.tracker.stages.upper_track import truth_track
    from armtrack.tracker.synthetic.scene_dir import SceneDir
    from armtrack.tracker.synthetic.upper_scene import render_upper_scene, upper_scene_from_mapping

    mapping = trap_scene_mapping(trap, rig="configs/rigs/tiny.yaml", fields={"noise_sigma": 0.5})
    scene = upper_scene_from_mapping(mapping)
    assert scene.config.n_frames == trap.n_frames and scene.config.noise_sigma == 0.5
    pose = scene.pose()
    assert np.allclose(pose.T_world_thorax, trap.truth.T_world_thorax, atol=1e-9)
    for i, side in enumerate(("right", "left")):
        q = torch.as_tensor(pose.shoulder_q[side])
        assert float(geodesic_angle(q, trap.params.shoulder_q[:, i]).max()) < 1e-9
        flex = np.degrees(trap.truth.elbow_rad[:, i])
        assert np.allclose(pose.elbow_flexion_deg[side], flex, atol=1e-9)
        pron = np.degrees(trap.truth.pronation_rad[:, i])
        assert np.allclose(pose.pronation_deg[side], pron, atol=1e-9)
    frames = [trap.straight_frames[-1], trap.flex_frames[-1]]
    render_upper_scene(scene, tmp_path / "trap", frames, depth=False)
    sd = SceneDir(tmp_path / "trap")
    assert sd.frames() == frames
    truth, _ = truth_track(sd, frames)
    assert np.allclose(truth.joints_mm, trap.truth.joints_mm[frames], atol=1e-6)


def test_scene_mapping_from_params_and_refusals(trap: TwistTrap) -> None:
    """Parameters (batch ``(F,)``) give the same mapping as the trap they came from; a thorax
    that leans forward and sideways and turns comes back from the scene's yaw, lean and side
    lean to 1e-9; anything else is refused with a message naming what was expected."""
    from scipy.spatial.transform import Rotation

    from armtrack.tracker.synthetic.upper_scene import upper_scene_from_mapping

    a = trap_scene_mapping(trap)
    b = trap_scene_mapping(trap.params, sizes=trap.sizes)
    assert a["right_arm"] == b["right_arm"] and a["thorax"] == b["thorax"]
    assert a["kind"] == "upper_body" and a["rig"] == "configs/rigs/default.yaml"
    R = trap.truth.T_world_thorax[:, :3, :3]
    tilt = Rotation.from_euler("xyz", [8.0, -5.0, 20.0], degrees=True).as_matrix()
    rv = torch.as_tensor(Rotation.from_matrix(tilt @ R).as_rotvec())
    tilted = dataclasses.replace(trap.params, thorax_rotvec=rv)
    scene = upper_scene_from_mapping(trap_scene_mapping(tilted, sizes=trap.sizes))
    T = forward_upper_body(tilted, trap.sizes).T_world_thorax.numpy()
    assert np.allclose(scene.pose().T_world_thorax, T, atol=1e-9)
    with pytest.raises(ValueError, match=r"batch shape \(F,\)"):
        trap_scene_mapping(trap.params[0])
    with pytest.raises(TypeError, match="TwistTrap or UpperBodyParams"):
        trap_scene_mapping({"kind": "upper_body"})  # type: ignore[arg-type]


# --------------------------------------------------------------------------------- the kit


@pytest.mark.parametrize("name", ["traps", "assertions", "tracking"])
def test_kit_docstring_examples_run(name: str) -> None:
    """The kit's docstring examples run (tests/test_doctests.py walks only the top level of
    ``armtrack``)."""
    import importlib

    mod = importlib.import_module(f"armtrack.testing.{name}")
    res = doctest.testmod(mod, optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS)
    assert res.failed == 0, f"{name}: {res.failed} of {res.attempted} examples failed"


def test_kit_exports_its_public_names() -> None:
    """Every name of ``armtrack.testing.__all__`` resolves (lazily) to its submodule's object."""
    from armtrack.testing import assertions, tracking, traps

    homes = (traps, assertions, tracking)
    for name in armtrack.testing.__all__:
        obj = getattr(armtrack.testing, name)
        assert any(getattr(m, name, None) is obj for m in homes), name
    assert set(armtrack.testing.__all__) == {n for m in homes for n in m.__all__}
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        armtrack.testing.nope  # noqa: B018
