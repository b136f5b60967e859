"""Scene files (strict YAML, path resolution, placement) and the scene folder's readers/writers."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from armtrack.config import ConfigError
from armtrack.limits.rotations import geodesic_angle
from armtrack.tracker.synthetic.scene import (
    Placement,
    load_scene,
    placement_to_T_world_thorax,
    save_scene,
    scene_from_mapping,
)
from armtrack.tracker.synthetic.scene_dir import SceneDir, SceneDirError, decode_depth, encode_depth

from .conftest import REPO

TINY = {"rig": "configs/rigs/tiny.yaml", "n_frames": 2}


def _write(path, text: str):
    path.write_text(text)
    return path


def test_default_placement_puts_the_shoulder_at_the_origin_facing_plus_y(body) -> None:
    T = placement_to_T_world_thorax(Placement(), body)
    np.testing.assert_allclose(T[:3, :3] @ body.shoulder_offset_mm + T[:3, 3], 0.0, atol=1e-12)
    np.testing.assert_allclose(T[:3, 0], [0, 1, 0])  # thorax X (forward) = world +Y
    np.testing.assert_allclose(T[:3, 1], [0, 0, 1])  # thorax Y (up) = world +Z
    T90 = placement_to_T_world_thorax(Placement(shoulder_mm=(10.0, 20.0, 30.0), yaw_deg=90.0), body)
    np.testing.assert_allclose(T90[:3, 0], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(
        T90[:3, :3] @ body.shoulder_offset_mm + T90[:3, 3], [10, 20, 30], atol=1e-9
    )


@pytest.mark.parametrize(
    ("yaml_text", "field"),
    [
        ("n_frames: 0\n", "n_frames"),
        ("fps: -1\n", "fps"),
        ("noise_sigma: -0.5\n", "noise_sigma"),
        ("colour: red\n", "unknown key 'colour'"),
        (
            "body: {upper_arm: {radius_mm: -4}}\n",
            r"body\.ArmBody\.upper_arm\.radius_mm|upper_arm\.radius_mm",
        ),
        ("motion: {keyframes: [{frame: 0, elevation_deg: 1}]}\n", "plane_deg"),
        (
            "motion: {keyframes: [{frame: 3, elevation_deg: 1, plane_deg: 0}, {frame: 1, elevation_deg: 2, plane_deg: 0}]}\n",
            r"keyframes\[1\]",
        ),
        ("T_world_thorax: [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n", "rigid"),
        (
            "placement: {yaw_deg: 3}\nT_world_thorax: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n",
            "not both",
        ),
        ("n_frames: [1\n", "not valid YAML"),
    ],
)
def test_bad_scene_files_name_file_and_field(tmp_path, yaml_text: str, field: str) -> None:
    f = _write(tmp_path / "bad_scene.yaml", "rig: configs/rigs/tiny.yaml\n" + yaml_text)
    with pytest.raises(ConfigError, match=r"bad_scene\.yaml") as err:
        load_scene(f)
    assert any(__import__("re").search(p, str(err.value)) for p in field.split("|")), str(err.value)


def test_missing_rig_names_the_field_and_paths(tmp_path) -> None:
    f = _write(tmp_path / "s.yaml", "rig: nowhere/rig.yaml\n")
    with pytest.raises(ConfigError, match=r"s\.yaml: rig: file 'nowhere/rig.yaml' not found"):
        load_scene(f)


def test_paths_relative_to_scene_file_first(tmp_path, repo) -> None:
    (tmp_path / "my_body.yaml").write_text("upper_arm: {length_mm: 280}\n")
    (tmp_path / "rig.yaml").write_text((repo / "configs/rigs/tiny.yaml").read_text())
    scene = load_scene(_write(tmp_path / "s.yaml", "rig: rig.yaml\nbody: my_body.yaml\n"))
    assert scene.body.upper_arm.length_mm == 280.0
    assert scene.rig_path == (tmp_path / "rig.yaml").resolve()
    assert len(scene.rig) == 4


def test_motion_outside_joint_range_is_fine() -> None:
    """A backwards-bent elbow and an impossible shoulder still pose (and would render)."""
    scene = scene_from_mapping(
        {
            **TINY,
            "motion": {
                "keyframes": [
                    {
                        "frame": 0,
                        "elevation_deg": 175.0,
                        "plane_deg": -150.0,
                        "twist_deg": 170.0,
                        "elbow_flexion_deg": -60.0,
                    }
                ]
            },
        }
    )
    pose = scene.pose([0, 1])
    assert torch.isfinite(pose.wrist_mm).all()


def test_resolved_scene_loads_back_identically(tmp_path) -> None:
    scene = scene_from_mapping(
        {
            **TINY,
            "seed": 4,
            "placement": {"yaw_deg": 10.0},
            "motion": {
                "keyframes": [
                    {"frame": 0, "quaternion": [0.5, 0.5, -0.5, -0.5]},
                    {
                        "time_s": 0.5,
                        "elevation_deg": 60.0,
                        "plane_deg": 30.0,
                        "elbow_flexion_deg": 20.0,
                    },
                ]
            },
        }
    )
    save_scene(scene, tmp_path / "scene.yaml")
    again = load_scene(tmp_path / "scene.yaml")
    assert again.fingerprint() == scene.fingerprint()
    assert again.config.motion == scene.config.motion
    different = scene_from_mapping({**TINY, "seed": 5})
    assert different.fingerprint() != scene.fingerprint()


def test_truth_matches_motion() -> None:
    scene = scene_from_mapping(
        {
            **TINY,
            "motion": {
                "keyframes": [
                    {
                        "frame": 0,
                        "elevation_deg": 80.0,
                        "plane_deg": 60.0,
                        "twist_deg": -20.0,
                        "elbow_flexion_deg": 100.0,
                    }
                ]
            },
        }
    )
    (rec,) = scene.truth([1])
    key = scene.config.motion.keyframes[0]
    q = torch.tensor(rec["shoulder_quaternion_wxyz"], dtype=torch.float64)
    assert float(geodesic_angle(q, key.shoulder_quaternion())) < 1e-9
    assert rec["swing_twist_deg"]["elevation"] == pytest.approx(80.0)
    assert rec["swing_twist_deg"]["twist"] == pytest.approx(-20.0)
    upper = np.linalg.norm(np.subtract(rec["elbow_mm"], rec["shoulder_mm"]))
    assert upper == pytest.approx(scene.body.upper_arm.length_mm)


def test_depth_encoding_round_trip() -> None:
    d = np.array([[0.0, 1234.56, 6553.5], [7000.0, np.nan, 0.04]], dtype=np.float32)
    enc = encode_depth(d)
    assert enc.dtype == np.uint16
    assert enc.tolist() == [[0, 12346, 65535], [0, 0, 0]]
    np.testing.assert_allclose(decode_depth(enc), [[0, 1234.6, 6553.5], [0, 0, 0]], atol=1e-3)


class _View:
    def __init__(self, h: int, w: int, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        self.depth_mm = rng.uniform(500, 3000, (h, w)).astype(np.float32)
        self.part_id = rng.integers(0, 5, (h, w), dtype=np.uint8)


def test_scene_dir_write_read_round_trip(tmp_path) -> None:
    sd = SceneDir(tmp_path / "d")
    views = {"a": _View(6, 8, 0), "b": _View(6, 8, 1)}
    assert not sd.is_frame_done(3, ["a", "b"])
    sd.write_frame(3, views)
    assert sd.is_frame_done(3, ["a", "b"]) and not sd.is_frame_done(4, ["a", "b"])
    imgs, depth, labels = (
        sd.read_images(3, ["a", "b"]),
        sd.read_depth(3, ["a", "b"]),
        sd.read_labels(3, ["a"]),
    )
    np.testing.assert_array_equal(imgs["b"], views["b"].rgb)  # RGB in, RGB out
    np.testing.assert_allclose(depth["a"], views["a"].depth_mm, atol=0.051)
    np.testing.assert_array_equal(labels["a"], views["a"].part_id)
    assert not list((tmp_path / "d").rglob("*.part")), "temporary files left behind"
    sd.depth_path("a", 3).unlink()
    assert sd.is_frame_done(3, ["a", "b"], depth=False) and not sd.is_frame_done(3, ["a", "b"])


def test_scene_dir_errors_name_the_path(tmp_path) -> None:
    sd = SceneDir(tmp_path)
    with pytest.raises(SceneDirError, match=r"000002\.png: file not found"):
        sd.read_images(2, ["cam0"])
    sd.image_path("cam0", 2).parent.mkdir(parents=True)
    sd.image_path("cam0", 2).write_bytes(b"not a png")
    with pytest.raises(SceneDirError, match="not a readable PNG"):
        sd.read_images(2, ["cam0"])
    with pytest.raises(SceneDirError, match=r"calibration\.yaml"):
        sd.rig()
    with pytest.raises(SceneDirError, match=r"truth\.json: file not found"):
        sd.read_truth()
    sd.truth_json.write_text("{")
    with pytest.raises(SceneDirError, match=r"truth\.json: not readable JSON"):
        sd.read_truth()


def test_truth_merges_by_frame(tmp_path) -> None:
    scene = scene_from_mapping({**TINY, "n_frames": 4})
    sd = SceneDir(tmp_path)
    sd.write_truth(scene.truth([0, 1]), fps=30.0, scene_fingerprint="x")
    sd.write_truth(scene.truth([3, 1]), fps=30.0, scene_fingerprint="x")
    truth = sd.read_truth()
    assert truth.frames.tolist() == [0, 1, 3]
    assert truth.shoulder_q.shape == (3, 4) and truth.T_world_thorax.shape == (3, 4, 4)
    assert truth.meta["units"]["length"] == "mm" and sd.truth_fingerprint() == "x"
    assert truth.index(3) == 2
    assert json.loads(sd.truth_json.read_text())["format"] == "armtrack-scene-truth"


PUBLIC = {
    "armtrack.tracker.fitting.body": {"ArmBody", "load_body", "PART_IDS"},
    "armtrack.tracker.fitting.primitives": {"body_primitives"},
    "armtrack.tracker.fitting.kinematics": {
        "ArmPose",
        "forward_kinematics",
        "forward_kinematics_matrix",
        "JOINTS",
        "PARENTS",
    },
    "armtrack.tracker.synthetic.motion": {
        "Keyframe",
        "MotionConfig",
        "sample_motion",
        "swing_twist_to_quaternion",
    },
    "armtrack.tracker.synthetic.scene": {
        "SceneConfig",
        "Scene",
        "load_scene",
        "save_scene",
        "scene_from_mapping",
    },
    "armtrack.tracker.synthetic.scene_dir": {
        "SceneDir",
        "SceneDirError",
        "SceneTruth",
        "encode_depth",
        "decode_depth",
    },
}


@pytest.mark.parametrize("module", sorted(PUBLIC))
def test_public_names_stay(module: str) -> None:
    import importlib

    mod = importlib.import_module(module)
    missing = PUBLIC[module] - set(mod.__all__)
    assert not missing, f"{module} lost public names {sorted(missing)}"
    for name in mod.__all__:
        assert hasattr(mod, name), f"{module}.__all__ lists {name!r}, which does not exist"


SAMPLES = REPO / "sample_scenes"


def test_sample_scenes_stay_small() -> None:
    """``sample_scenes/`` stays under 12 MB on disk (4 KiB blocks, as ``du`` counts)."""
    files = [p for p in SAMPLES.rglob("*") if p.is_file()]
    blocks = sum(-(-p.stat().st_size // 4096) * 4096 for p in files)
    assert blocks < 12 * 1024**2, f"sample_scenes/ takes {blocks / 1024**2:.1f} MB (limit 12 MB)"


@pytest.mark.parametrize("name", ["inverted_arm", "reach", "circumduction", "wave"])
def test_sample_scenes_load(name: str) -> None:
    scene = load_scene(SAMPLES / name / "scene.yaml")
    assert scene.config.name == name
    pose = scene.pose(list(scene.frames))
    assert torch.isfinite(pose.wrist_mm).all()


def test_shipped_inverted_arm_is_up_to_date() -> None:
    """The pre-rendered frames belong to the scene file as it is now (else: re-render it)."""
    sd = SceneDir(SAMPLES / "inverted_arm")
    if not sd.truth_json.is_file():
        pytest.skip("inverted_arm is not rendered in this checkout")
    scene = load_scene(sd.scene_yaml)
    assert sd.truth_fingerprint() == scene.fingerprint(), (
        "sample_scenes/inverted_arm is stale: armtrack render sample_scenes/inverted_arm/scene.yaml "
        "-o sample_scenes/inverted_arm --overwrite --no-depth"
    )
    assert all(sd.is_frame_done(f, scene.rig.names, depth=False) for f in scene.frames)
    truth = sd.read_truth()
    assert truth.frames.tolist() == list(scene.frames)
    expect = scene.truth([0, scene.config.n_frames - 1])
    np.testing.assert_allclose(truth.wrist_mm[[0, -1]], [r["wrist_mm"] for r in expect], atol=1e-6)


def test_truth_quaternion_signs_do_not_depend_on_the_frames_asked() -> None:
    scene = load_scene(SAMPLES / "inverted_arm" / "scene.yaml")
    full, part = scene.truth(), scene.truth([30, 5])
    assert part[0]["shoulder_quaternion_wxyz"] == full[30]["shoulder_quaternion_wxyz"]
    assert part[1]["shoulder_quaternion_wxyz"] == full[5]["shoulder_quaternion_wxyz"]


KEYS = "motion: {keyframes: [{frame: 0, elevation_deg: 10, plane_deg: 0}, {frame: 1, elevation_deg: 20, plane_deg: 0}]}\n"


@pytest.mark.parametrize(
    ("yaml_text", "expected"),
    [
        (
            "motion: {keyframes: [{frame: 0, elevation_deg: 10, plane_deg: 0, elbow_flexion_deg: .nan}]}\n",
            r"motion\.keyframes\.0\.elbow_flexion_deg: Input should be a finite number \(got nan\)",
        ),
        ("noise_sigma: .inf\n", r"noise_sigma: Input should be a finite number \(got inf\)"),
        ("fps: .nan\n", r"fps: Input should be a finite number"),
        ("placement: {shoulder_mm: [0, .inf, 0]}\n", r"placement\.shoulder_mm\.1"),
        ("background: {wall_y_mm: .nan}\n", r"background\.wall_y_mm"),
        (
            "n_frames: 60\nmotion: {keyframes: [{frame: 0, elevation_deg: 10, plane_deg: 0}, "
            "{frame: 500, elevation_deg: 20, plane_deg: 0}]}\n",
            r"motion\.keyframes\[1\]\.frame = 500 is after the scene's last frame 59 \(n_frames: 60\)",
        ),
        (
            "n_frames: 2\nfps: 10\nmotion: {keyframes: [{time_s: 0, elevation_deg: 10, plane_deg: 0}, "
            "{time_s: 1, elevation_deg: 20, plane_deg: 0}]}\n",
            r"keyframes\[1\]\.time_s = 1 is after the scene's last frame 1",
        ),
    ],
)
def test_non_finite_and_out_of_range_values_are_refused(
    tmp_path, yaml_text: str, expected: str
) -> None:
    # regression: NaN / inf and a keyframe past the end passed validation
    f = _write(tmp_path / "bad_scene.yaml", "rig: configs/rigs/tiny.yaml\n" + yaml_text)
    with pytest.raises(ConfigError, match=expected) as err:
        load_scene(f, strict=True)
    assert "\n" not in str(err.value) and len(str(err.value)) < 250, str(err.value)


def test_a_scene_cut_short_on_purpose_keeps_its_later_keyframes(tmp_path, caplog) -> None:
    f = _write(tmp_path / "s.yaml", "rig: configs/rigs/tiny.yaml\n" + KEYS)
    with caplog.at_level("INFO"):
        scene = load_scene(f, ["n_frames=1"], strict=True)
    assert scene.config.n_frames == 1 and "keyframes[1]" in caplog.text
    _write(f, "rig: configs/rigs/tiny.yaml\nn_frames: 1\n" + KEYS)  # a resolved, cut-short scene
    assert load_scene(f).config.n_frames == 1


def test_a_camera_facing_away_from_the_subject_is_refused(tmp_path) -> None:
    rig = (REPO / "configs" / "rigs" / "tiny.yaml").read_text()
    away = rig.replace("target_mm: [200.0, 200.0, -150.0]", "target_mm: [1449.5, 3766.6, 350.0]", 1)
    _write(tmp_path / "rig.yaml", away)
    f = _write(tmp_path / "s.yaml", "rig: rig.yaml\nn_frames: 1\n")
    with pytest.raises(ConfigError, match=r"camera 'cam0' faces away from the subject"):
        load_scene(f, strict=True)
    assert load_scene(f).rig.names[0] == "cam0"  # a scene folder's own file still loads


def test_a_render_that_fails_writes_nothing(tmp_path, monkeypatch) -> None:
    # regression: a failed render left calibration.yaml, scene.yaml and truth.json behind
    from armtrack.tracker.synthetic import scene as scene_mod

    scene = scene_from_mapping(TINY)

    def broken(self, frame, **kw):  # type: ignore[no-untyped-def]
        raise ValueError("cannot render")

    monkeypatch.setattr(scene_mod.Scene, "render_frame", broken)
    with pytest.raises(ValueError, match="cannot render"):
        scene_mod.render_scene(scene, tmp_path / "out")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*"))
    with pytest.raises(ValueError, match=r"outside the scene, which has frames 0…1"):
        scene_mod.render_scene(scene_from_mapping(TINY), tmp_path / "out2", [1, 2])
    assert not (tmp_path / "out2").exists()


@pytest.mark.parametrize(
    "yaml_text",
    [
        "placement: {yaw_deg: 3}\nT_world_thorax: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n",
        "motion: {keyframes: [{frame: 0, elevation_deg: 1}]}\n",
    ],
)
def test_validation_errors_do_not_append_the_whole_config(tmp_path, yaml_text: str) -> None:
    # regression: a cross-field error was followed by "(got {...every field of the scene...})"
    f = _write(tmp_path / "s.yaml", "rig: configs/rigs/tiny.yaml\ndescription: " + "x" * 300 + "\n")
    f.write_text(f.read_text() + yaml_text)
    with pytest.raises(ConfigError) as err:
        load_scene(f)
    assert "got {" not in str(err.value) and "xxxxxxxx" not in str(err.value), str(err.value)
    assert len(str(err.value)) < 250
