"""`armtrack render` end to end on a 2-frame scene with the tiny rig (4 cameras, 160×120)."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from armtrack.cli import app
from armtrack.tracker.synthetic.scene import load_scene
from armtrack.tracker.synthetic.scene_dir import SceneDir

SCENE = """\
name: cli_test
rig: configs/rigs/tiny.yaml
n_frames: 2
seed: 7
noise_sigma: 1.0
motion:
  keyframes:
    - {frame: 0, elevation_deg: 75, plane_deg: 60, twist_deg: 0, elbow_flexion_deg: 100}
    - {frame: 1, elevation_deg: 80, plane_deg: 60, twist_deg: 45, elbow_flexion_deg: 20}
"""


def _run(*args: str):
    return CliRunner().invoke(app, ["render", *args], catch_exceptions=False)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("render")
    scene_file = root / "scene_in.yaml"
    scene_file.write_text(SCENE)
    out = root / "out"
    res = _run(str(scene_file), "-o", str(out))
    assert res.exit_code == 0, res.output
    return scene_file, out, res


def test_files_written(rendered) -> None:
    _, out, res = rendered
    assert "rendered 2 frame(s)" in res.output
    sd = SceneDir(out)
    cams = sd.cameras()
    assert cams == ("cam0", "cam1", "cam2", "cam3")
    for f in (0, 1):
        assert sd.is_frame_done(f)
        for cam in cams:
            for p in (sd.image_path(cam, f), sd.depth_path(cam, f), sd.label_path(cam, f)):
                assert p.is_file(), p
    assert not list(out.rglob("*.part"))
    assert sd.scene_yaml.is_file() and sd.truth_json.is_file()


def test_images_depth_labels_agree(rendered) -> None:
    out = rendered[1]
    sd = SceneDir(out)
    rgb, depth, labels = sd.read_images(0), sd.read_depth(0), sd.read_labels(0)
    for cam in sd.cameras():
        assert rgb[cam].shape == (120, 160, 3) and rgb[cam].dtype == np.uint8
        assert depth[cam].shape == (120, 160) and labels[cam].shape == (120, 160)
        arm = np.isin(labels[cam], [2, 3, 4])
        assert arm.any(), f"{cam}: no arm pixel"
        d = depth[cam][arm]
        assert (d > 1000).all() and (d < 4000).all(), (
            f"{cam}: arm depth {d.min():.0f}…{d.max():.0f} mm"
        )


def test_truth_values(rendered) -> None:
    scene_file, out, _ = rendered
    sd = SceneDir(out)
    truth = sd.read_truth()
    assert truth.frames.tolist() == [0, 1]
    expect = load_scene(scene_file).truth([0, 1])
    for i, rec in enumerate(expect):
        np.testing.assert_allclose(truth.wrist_mm[i], rec["wrist_mm"], atol=1e-9)
        np.testing.assert_allclose(truth.shoulder_q[i], rec["shoulder_quaternion_wxyz"], atol=1e-12)
    assert truth.elbow_flexion_deg.tolist() == pytest.approx([100.0, 20.0])
    np.testing.assert_allclose(truth.shoulder_mm, 0.0, atol=1e-9)  # default placement
    # The saved resolved scene renders the same images.
    assert load_scene(sd.scene_yaml).fingerprint() == load_scene(scene_file).fingerprint()


def test_rerun_skips_then_overwrite_rerenders(rendered) -> None:
    scene_file, out, _ = rendered
    sd = SceneDir(out)
    before = sd.image_path("cam2", 1).stat().st_mtime_ns
    res = _run(str(scene_file), "-o", str(out))
    assert res.exit_code == 0 and "rendered 0 frame(s), skipped 2" in res.output, res.output
    assert sd.image_path("cam2", 1).stat().st_mtime_ns == before
    img = sd.read_images(1)["cam2"]
    res = _run(str(scene_file), "-o", str(out), "--overwrite", "--frames", "1:")
    assert res.exit_code == 0 and "rendered 1 frame(s)" in res.output, res.output
    np.testing.assert_array_equal(sd.read_images(1)["cam2"], img)  # deterministic
    assert sd.read_truth().frames.tolist() == [0, 1]  # merged, not replaced


def test_changed_scene_needs_overwrite(rendered) -> None:
    scene_file, out, _ = rendered
    res = _run(str(scene_file), "-o", str(out), "--seed", "8")
    assert res.exit_code == 2 and "different scene" in res.output


def test_no_depth_and_frame_range(tmp_path, rendered) -> None:
    scene_file, _, _ = rendered
    out = tmp_path / "nd"
    res = _run(str(scene_file), "-o", str(out), "--no-depth", "--frames", "0:1")
    assert res.exit_code == 0, res.output
    sd = SceneDir(out)
    assert sd.is_frame_done(0, depth=False) and not sd.depth_path("cam0", 0).exists()
    assert not sd.image_path("cam0", 1).exists()
    assert sd.read_truth().frames.tolist() == [0]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("n_frames: 0\n", "n_frames"),
        ("rig: configs/rigs/tiny.yaml\nnoise: 3\n", "unknown key 'noise'"),
        ("a: [\n", "not valid YAML"),
    ],
)
def test_bad_yaml_errors(tmp_path, text: str, message: str) -> None:
    f = tmp_path / "broken.yaml"
    f.write_text(text)
    res = _run(str(f), "-o", str(tmp_path / "o"))
    assert res.exit_code == 2
    assert "broken.yaml" in res.output and message in res.output, res.output
    assert not (tmp_path / "o").exists()


def test_bad_frame_range(rendered, tmp_path) -> None:
    scene_file, _, _ = rendered
    res = _run(str(scene_file), "-o", str(tmp_path / "o"), "--frames", "5:9")
    assert res.exit_code == 2 and "selects no frame" in res.output
