"""Upper-body scenes: the blended surface, part labels, the left-arm mirror, truth round trips,
scene validation and renders into a scene folder (tiny rig, coarse grid, few frames)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from armtrack.config import ConfigError
from armtrack.limits.frames import frames_from_markers
from armtrack.limits.rotations import geodesic_angle
from armtrack.tracker.synthetic.scene_dir import SceneDir
from armtrack.tracker.synthetic.soft_body import SoftBodyConfig, body_mesh, body_sdf, smooth_min
from armtrack.tracker.synthetic.upper_body import (
    UpperBodyPose,
    UpperBodySizes,
    forward_kinematics,
)
from armtrack.tracker.synthetic.upper_scene import (
    is_upper_scene_file,
    load_upper_scene,
    render_upper_scene,
    upper_scene_from_mapping,
)

REPO = Path(__file__).resolve().parents[2]
COARSE = SoftBodyConfig(grid_mm=20.0, noise_mm=0.0)
SCENES = ("upper_inverted_arm", "upper_reach", "upper_wave")


def _tiny(**extra: object) -> dict:
    return {
        "kind": "upper_body",
        "name": "tiny_upper",
        "rig": "configs/rigs/tiny.yaml",
        "n_frames": 2,
        "surface": {"grid_mm": 20.0, "noise_mm": 1.0},
        "right_arm": {
            "keyframes": [
                {"frame": 0, "elevation_deg": 60, "plane_deg": 45, "elbow_flexion_deg": 80},
                {
                    "frame": 1,
                    "elevation_deg": 70,
                    "plane_deg": 45,
                    "elbow_flexion_deg": 60,
                    "pronation_deg": 30,
                },
            ]
        },
        **extra,
    }


def _pose(elev: float, plane: float, twist: float, flex: float, pron: float) -> UpperBodyPose:
    from armtrack.tracker.synthetic.motion import swing_twist_to_quaternion

    q = swing_twist_to_quaternion(*(torch.tensor(float(v)) for v in (elev, plane, twist)))
    pose = UpperBodyPose.rest(1)
    for s in ("right", "left"):
        pose.shoulder_q[s][0] = q.numpy()
        pose.elbow_flexion_deg[s][0] = flex
        pose.pronation_deg[s][0] = pron
    return pose


def test_smooth_min_bounds() -> None:
    a, b = np.linspace(-50, 50, 101), np.zeros(101)
    s = smooth_min(a, b, 30.0)
    assert (s <= np.minimum(a, b) + 1e-12).all()
    assert (s >= np.minimum(a, b) - 30.0 / 4 - 1e-12).all()
    far = np.abs(a) >= 30.0
    np.testing.assert_array_equal(s[far], np.minimum(a, b)[far])


def test_blended_surface_continuous_and_near_the_parts() -> None:
    body, pose = UpperBodySizes(), _pose(90, 0, 0, 0, 0)  # arms straight out to the sides
    j = forward_kinematics(pose, body)
    # along a line through the body the field changes no faster than its Lipschitz bound
    x = np.linspace(-600.0, 600.0, 2401)
    line = np.stack([np.zeros_like(x), np.full_like(x, -80.0), x], 1)
    d = body_sdf(line, pose, body, SoftBodyConfig(noise_mm=2.0))
    assert np.abs(np.diff(d)).max() <= 1.5 * (x[1] - x[0]) + 1e-9
    # mid upper arm and mid forearm, away from the joints: the surface is the tapered limb's
    a = j.right
    up_mid = 0.5 * (a.shoulder_mm[0] + a.elbow_mm[0])
    fo_mid = 0.5 * (a.elbow_mm[0] + a.wrist_mm[0])
    r_up = 0.5 * (body.upper_arm.proximal_radius_mm + body.upper_arm.distal_radius_mm)
    r_fo = 0.5 * (body.forearm.proximal_radius_mm + body.forearm.distal_radius_mm)
    pts = up_mid + np.array([[0, r_up, 0], [0, 0, 0], [0, 0, 0]])
    pts[1:] = fo_mid + np.array([[0, -r_fo, 0], [r_fo, 0, 0]])
    plain = body_sdf(pts, pose, body, SoftBodyConfig(noise_mm=0.0))
    assert np.abs(plain).max() < 1.0, plain
    noisy = body_sdf(pts, pose, body, SoftBodyConfig(noise_mm=2.0))
    assert np.abs(noisy).max() < 9.0, noisy  # a displacement of a few mm


def test_mesh_lies_on_the_surface_and_labels_parts() -> None:
    body, pose = UpperBodySizes(), _pose(40, 90, 0, 90, 0)
    mesh = body_mesh(pose, body, COARSE)
    d = body_sdf(mesh.vertices, pose, body, COARSE)
    assert np.abs(d).max() < 0.1 * COARSE.grid_mm * 3
    assert sorted(set(mesh.part_ids.tolist())) == [1, 2, 3, 4, 5, 6, 7]
    j = forward_kinematics(pose, body)
    centroids = mesh.vertices[mesh.triangles].mean(1)
    for side, hand_id in (("right", 4), ("left", 7)):
        near = np.linalg.norm(centroids - j.arm(side).hand_mm[0], axis=1) < 30.0
        assert near.any() and (mesh.part_ids[near] == hand_id).all()
    chest = np.linalg.norm(centroids - [50.0, -150.0, 0.0], axis=1) < 40.0  # front of the chest
    assert chest.any() and (mesh.part_ids[chest] == 1).all()


def test_convention_left_arm_is_the_mirror_of_the_right() -> None:
    body, pose = UpperBodySizes(), _pose(55, 70, 30, 75, 40)
    j = forward_kinematics(pose, body)  # thorax at the origin: thorax frame = world
    M = np.array([1.0, 1.0, -1.0])
    for k in ("shoulder_mm", "elbow_mm", "wrist_mm", "hand_mm", "thumb_tip_mm"):
        np.testing.assert_allclose(getattr(j.left, k), getattr(j.right, k) * M, atol=1e-9)
    # the mirrored pose gives the mirrored body
    rng = np.random.default_rng(0)
    p = rng.uniform([-300, -700, -600], [400, 300, 600], size=(2000, 3))
    cfg = SoftBodyConfig(noise_mm=0.0)
    np.testing.assert_allclose(
        body_sdf(p, pose, body, cfg), body_sdf(p * M, pose, body, cfg), atol=1e-6
    )


def _thorax_markers(T: np.ndarray) -> dict[str, np.ndarray]:
    local = {"IJ": (0, 0, 0), "C7": (-100, 0, 0), "PX": (0, -200, 0), "T8": (-100, -200, 0)}
    return {k: (T[:, :3, :3] @ np.asarray(v, float) + T[:, :3, 3]) for k, v in local.items()}


def _check_limits_frames(truth_side: dict, T: np.ndarray, side: str) -> None:
    """``frames_from_markers`` on the truth's joint positions gives the truth's numbers."""
    markers = {
        "shoulder": truth_side["shoulder_mm"],
        "elbow": truth_side["elbow_mm"],
        "wrist": truth_side["wrist_mm"],
        **_thorax_markers(T),
    }
    f = frames_from_markers(markers, side=side, reference="isb")
    assert f.valid.all(), f.reasons
    err = geodesic_angle(f.quaternions, torch.as_tensor(truth_side["shoulder_q"]))
    assert float(err.max()) < 1e-6
    np.testing.assert_allclose(
        f.elbow_flexion_deg.numpy(), truth_side["elbow_flexion_deg"], atol=1e-6
    )


def test_render_tiny_scene_folder_and_truth_round_trip(tmp_path: Path) -> None:
    scene = upper_scene_from_mapping(
        _tiny(thorax={"keyframes": [{"frame": 0, "position_mm": [0, 0, 50], "yaw_deg": 10,
                                     "lean_deg": 5}]})
    )  # fmt: skip
    out = tmp_path / "scene"
    result = render_upper_scene(scene, out)
    assert result.rendered == (0, 1)
    sd = SceneDir(out)
    assert sd.frames() == [0, 1] and sd.is_frame_done(1, scene.rig.names)
    truth = sd.read_truth()
    assert truth.left is not None and truth.pronation_deg is not None
    assert (
        truth.meta["kind"] == "upper_body" and truth.meta["body"]["upper_arm"]["length_mm"] == 300
    )
    np.testing.assert_allclose(truth.pronation_deg, [0.0, 30.0])
    # the truth's joints are the forward kinematics of the truth's own numbers
    pose = UpperBodyPose(
        truth.T_world_thorax,
        {"right": truth.shoulder_q, "left": truth.left["shoulder_q"]},
        {"right": truth.elbow_flexion_deg, "left": truth.left["elbow_flexion_deg"]},
        {"right": truth.pronation_deg, "left": truth.left["pronation_deg"]},
    )
    j = forward_kinematics(pose, scene.body)
    for k in ("shoulder_mm", "elbow_mm", "wrist_mm", "hand_mm"):
        np.testing.assert_allclose(getattr(j.right, k), getattr(truth, k), atol=1e-9)
        np.testing.assert_allclose(getattr(j.left, k), truth.left[k], atol=1e-9)
    right = {
        "shoulder_q": truth.shoulder_q,
        "elbow_flexion_deg": truth.elbow_flexion_deg,
        **{k: getattr(truth, k) for k in ("shoulder_mm", "elbow_mm", "wrist_mm")},
    }
    _check_limits_frames(right, truth.T_world_thorax, "right")
    _check_limits_frames(truth.left, truth.T_world_thorax, "left")
    labels = np.concatenate([v.ravel() for v in sd.read_labels(0).values()])
    assert {1, 2, 3, 5, 6} <= set(labels.tolist())
    assert is_upper_scene_file(sd.scene_yaml)
    again = load_upper_scene(sd.scene_yaml)
    assert again.fingerprint() == scene.fingerprint() == truth.meta["scene_fingerprint"]


def test_light_varies_per_frame_and_is_seeded() -> None:
    scene = upper_scene_from_mapping(_tiny())
    lights = [scene.config.lighting.light(f) for f in (0, 7, 7)]
    assert lights[1] == lights[2] and lights[0] != lights[1]
    assert abs(np.linalg.norm(lights[0].direction) - 1.0) < 1e-9


def test_failed_render_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from armtrack.tracker.synthetic.upper_scene import UpperScene

    scene = upper_scene_from_mapping(_tiny())
    real = UpperScene.render_frame

    def flaky(self: UpperScene, frame: int, **kw: object) -> object:
        if frame == 1:
            raise RuntimeError("disk on fire")
        return real(self, frame, **kw)

    monkeypatch.setattr(UpperScene, "render_frame", flaky)
    with pytest.raises(RuntimeError, match="disk on fire"):
        render_upper_scene(scene, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


def test_render_refuses_a_full_folder_and_bad_frames(tmp_path: Path) -> None:
    scene = upper_scene_from_mapping(_tiny())
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="--overwrite"):
        render_upper_scene(scene, tmp_path / "out")
    with pytest.raises(ValueError, match="scene folder"):
        render_upper_scene(scene, tmp_path / "out", overwrite=True)
    with pytest.raises(ValueError, match="outside the scene"):
        render_upper_scene(scene, tmp_path / "new", [5])
    assert (tmp_path / "out" / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


@pytest.mark.parametrize(
    ("patch", "message"),
    [
        ({"colour": 1}, "colour"),
        ({"n_frames": 0}, "n_frames"),
        ({"noise_sigma": float("nan")}, "noise_sigma"),
        ({"kind": "arm"}, "kind"),
        (
            {"left_arm": {"keyframes": [
                {"frame": 3, "elevation_deg": 0, "plane_deg": 0},
                {"frame": 2, "elevation_deg": 0, "plane_deg": 0}]}},
            "strictly increasing",
        ),
        ({"thorax": {"keyframes": [{"frame": 0, "time_s": 0.0}]}}, "exactly one"),
        ({"surface": {"grid_mm": 0.1}}, "grid_mm"),
        ({"lighting": {"direction": [0, 0, 0]}}, "non-zero"),
        ({"body": {"upper_arm": {"length_mm": -1, "proximal_radius_mm": 1,
                                 "distal_radius_mm": 1}}}, "length_mm"),
    ],
)  # fmt: skip
def test_scene_validation_errors(patch: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        upper_scene_from_mapping({**_tiny(), **patch})


def test_camera_behind_the_body_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "scene.yaml"
    import yaml

    data = _tiny(thorax={"keyframes": [{"frame": 0, "position_mm": [0, 4000, 0]}]})
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="faces away"):
        load_upper_scene(p, strict=True)


@pytest.mark.parametrize("name", SCENES)
def test_sample_scenes_load(name: str) -> None:
    path = REPO / "sample_scenes" / name / "scene.yaml"
    assert is_upper_scene_file(path)
    scene = load_upper_scene(path, strict=True)
    assert 30 <= scene.config.n_frames <= 60 and scene.config.background.enabled
    assert scene.config.noise_sigma > 0
    assert not is_upper_scene_file(REPO / "sample_scenes" / "inverted_arm" / "scene.yaml")


def test_render_stage_dispatches_on_kind(tmp_path: Path) -> None:
    import yaml

    from armtrack.tracker.stages.scenes import render_scene_file

    p = tmp_path / "tiny.yaml"
    p.write_text(yaml.safe_dump({**_tiny(), "rig": str(REPO / "configs/rigs/tiny.yaml")}))
    _, out, result = render_scene_file(p, tmp_path / "out", frames="0:1")
    assert result.rendered == (0,)
    assert SceneDir(out).read_truth().left is not None
