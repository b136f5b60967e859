"""Stereo: rectification, matching against rendered ground truth, fusion and filtering."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from armtrack.config import ConfigError, load_config
from armtrack.tracker.sensing import pointcloud as pc_mod
from armtrack.tracker.sensing import stereo as stereo_mod
from armtrack.tracker.sensing.cameras import Camera, Rig, load_rig
from armtrack.tracker.sensing.pointcloud import FusedCloud, frame_point_cloud, read_ply, write_ply
from armtrack.tracker.sensing.stereo import (
    StereoConfig,
    StereoError,
    calibrate_pair,
    depth_quality,
    match_pair,
    stereo_pair_points,
)
from armtrack.tracker.synthetic.render import Primitive, render_views

TINY = Path(__file__).resolve().parents[2] / "configs" / "rigs" / "tiny.yaml"
# full-resolution matching on the tiny rig (its 160x120 images are already small)
CFG = StereoConfig(scale=1.0)
SPHERE_C, SPHERE_R = np.array([250.0, 300.0, -150.0]), 160.0


def _pose(t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def scene() -> tuple[Rig, dict]:
    rig = load_rig(TINY)
    prims = [
        Primitive(
            "torso", 1, "ellipsoid", _pose((-150.0, -50.0, -250.0)), (170.0, 110.0, 300.0), 1
        ),
        Primitive("hand", 4, "sphere", _pose(tuple(SPHERE_C)), (SPHERE_R,), 4),
    ]
    return rig, render_views(prims, rig, seed=0)


def test_public_names() -> None:
    for n in (
        "StereoConfig",
        "calibrate_pair",
        "match_pair",
        "stereo_pair_points",
        "depth_quality",
    ):
        assert n in stereo_mod.__all__
    for n in ("FusedCloud", "frame_point_cloud"):
        assert n in pc_mod.__all__


def test_rectified_rows_agree() -> None:
    """A world point lands on the same row of both rectified images (through the lens distortion)."""
    rig = load_rig(TINY)
    for a, b in rig.pairs:
        calib = calibrate_pair(rig[a], rig[b])
        P = np.random.default_rng(0).uniform([-200, -200, -500], [600, 600, 200], size=(50, 3))
        rows = []
        for cam, R, Pm in ((rig[a], calib.R1, calib.P1), (rig[b], calib.R2, calib.P2)):
            uv, _ = cam.project(P)
            rect = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist, R=R, P=Pm).reshape(
                -1, 2
            )
            rows.append(rect)
        dv = np.abs(rows[0][:, 1] - rows[1][:, 1])
        assert dv.max() < 1e-3, f"pair {a}-{b}: worst row mismatch {dv.max():.3g} px"
        assert (rows[0][:, 0] - rows[1][:, 0] > 0).all()  # positive disparity
        np.testing.assert_allclose(
            calib.baseline_mm, np.linalg.norm(rig[a].center_mm - rig[b].center_mm), rtol=1e-6
        )


def _cam(
    name: str, eye: tuple[float, float, float], target: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> Camera:
    return Camera.look_at(name, eye, target, fx=200.0, width=160, height=120)


@pytest.mark.parametrize(
    ("left", "right", "message"),
    [
        (("a", (0.0, 2000.0, 0.0)), ("b", (0.0, 2000.0, 0.0)), "coincide"),
        (("a", (-125.0, 2000.0, 0.0)), ("b", (125.0, -2000.0, 0.0)), "facing apart"),
        (("a", (-125.0, 2000.0, 0.0)), ("b", (125.0, 2000.0, 0.0)), "swap"),
        (("a", (0.0, 2000.0, 0.0)), ("b", (0.0, 2000.0, 250.0)), "vertically"),
    ],
)
def test_unrectifiable_pairs_fail_clearly(left: tuple, right: tuple, message: str) -> None:
    with pytest.raises(StereoError, match=message) as info:
        calibrate_pair(_cam(left[0], left[1]), _cam(right[0], right[1]))
    assert "pair (a, b)" in str(info.value)


def _true_rect_disparity(calib, centre: np.ndarray, radius: float) -> np.ndarray:
    """Exact disparity of a sphere in the rectified left view, by ray casting (independent of the renderer)."""
    W, H = calib.size
    f, cx, cy = calib.P1[0, 0], calib.P1[0, 2], calib.P1[1, 2]
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.stack([(u - cx) / f, (v - cy) / f, np.ones_like(u)], -1)
    T_rect_world = np.linalg.inv(calib.T_world_rect)
    c = T_rect_world[:3, :3] @ centre + T_rect_world[:3, 3]
    a = (rays * rays).sum(-1)
    b = -2 * (rays * c).sum(-1)
    disc = b * b - 4 * a * ((c * c).sum() - radius**2)
    z = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)  # rays have z = 1, so t is the z-depth
    return np.where(disc > 0, f * calib.baseline_mm / z, np.nan).astype(np.float32)


def test_depth_quality_of_an_exact_disparity_is_zero(scene) -> None:
    rig, views = scene
    calib = calibrate_pair(rig["cam0"], rig["cam1"])
    d = _true_rect_disparity(calib, SPHERE_C, SPHERE_R)
    v = views["cam0"]
    q = depth_quality(d, calib, v.depth_mm, v.part_id, parts=(4,))
    assert q["n_pixels"] > 300
    assert q["completeness"] > 0.97
    assert q["median_mm"] < 1.0, q


def test_stereo_recovers_the_rendered_depth(scene) -> None:
    rig, views = scene
    for a, b in rig.pairs:
        calib = calibrate_pair(rig[a], rig[b])
        r = match_pair(views[a].rgb, views[b].rgb, calib, CFG)
        q = depth_quality(r.disparity, calib, views[a].depth_mm, views[a].part_id, parts=(4,))
        # tiny images: one pixel of disparity is ~ 60 mm at 2 m, so the bounds are loose
        assert q["completeness"] > 0.7 and q["median_mm"] < 25.0, (a, b, q)
        assert r.points.dtype == np.float32 and r.points.shape == r.colors.shape == r.normals.shape


def test_fused_cloud_lies_on_the_surfaces(scene) -> None:
    rig, views = scene
    cloud = frame_point_cloud({n: v.rgb for n, v in views.items()}, rig, CFG)
    assert isinstance(cloud, FusedCloud) and cloud.points.dtype == np.float32
    assert len(cloud.points) > 200 and cloud.n_raw >= len(cloud.points)
    lo, hi = np.array(CFG.roi_min_mm), np.array(CFG.roi_max_mm)
    assert ((cloud.points >= lo) & (cloud.points <= hi)).all()
    near = np.linalg.norm(cloud.points - SPHERE_C, axis=1) < SPHERE_R + 100
    dist = np.abs(np.linalg.norm(cloud.points[near] - SPHERE_C, axis=1) - SPHERE_R)
    assert near.sum() > 50 and np.median(dist) < 15.0, np.median(dist)
    # normals of the sphere's points point outward (toward the cameras)
    radial = (cloud.points[near] - SPHERE_C) / np.linalg.norm(
        cloud.points[near] - SPHERE_C, axis=1, keepdims=True
    )
    has = np.abs(cloud.normals[near]).sum(1) > 0
    assert has.mean() > 0.5 and np.median((cloud.normals[near][has] * radial[has]).sum(1)) > 0.8
    for k in ("match", "voxel", "outliers", "total"):
        assert k in cloud.timings


def test_right_matcher_and_no_filtering(scene) -> None:
    rig, views = scene
    imgs = {n: v.rgb for n, v in views.items()}
    full = frame_point_cloud(
        imgs, rig, StereoConfig(scale=1.0, lr_check="right_matcher", mode="sgbm")
    )
    raw = frame_point_cloud(imgs, rig, StereoConfig(scale=1.0, filter_cloud=False, lr_check="off"))
    assert len(full.points) > 100 and len(raw.points) > len(full.points)
    assert "voxel" not in raw.timings


def test_stereo_pair_points_and_half_scale(scene) -> None:
    rig, views = scene
    calib = calibrate_pair(rig["cam2"], rig["cam3"], scale=0.5)
    assert calib.size == (80, 60)
    pts, cols = stereo_pair_points(
        views["cam2"].rgb, views["cam3"].rgb, calib, StereoConfig(scale=0.5)
    )
    assert pts.shape[1] == 3 and cols.dtype == np.uint8 and len(pts) == len(cols)


def test_bad_inputs(scene, tmp_path: Path) -> None:
    rig, views = scene
    calib = calibrate_pair(rig["cam0"], rig["cam1"])
    with pytest.raises(ValueError, match=r"uint8 RGB"):
        match_pair(views["cam0"].rgb.astype(np.float32), views["cam1"].rgb, calib, CFG)
    with pytest.raises(ValueError, match="160x120"):
        match_pair(views["cam0"].rgb[:50], views["cam1"].rgb, calib, CFG)
    with pytest.raises(ValueError, match="missing the images"):
        frame_point_cloud({"cam0": views["cam0"].rgb}, rig, CFG)
    with pytest.raises(ConfigError, match="blocksize"):
        load_config(StereoConfig, {"blocksize": 5})
    with pytest.raises(ConfigError, match="odd"):
        load_config(StereoConfig, {"block_size": 4})


def test_ply_round_trip(scene, tmp_path: Path) -> None:
    rig, views = scene
    cloud = frame_point_cloud({n: v.rgb for n, v in views.items()}, rig, CFG)
    path = tmp_path / "000000.ply"
    write_ply(cloud, str(path))
    pts, _nrm, col = read_ply(str(path))
    np.testing.assert_allclose(pts, cloud.points, atol=1e-3)
    np.testing.assert_array_equal(col, cloud.colors)
    assert not list(tmp_path.glob(".*"))


def _scene_folder(root: Path, rig: Rig, views_per_frame: list[dict]) -> None:
    from armtrack.tracker.sensing.cameras import write_calibration
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    sd = SceneDir(root)
    write_calibration(rig, sd.calibration_yaml)
    for f, views in enumerate(views_per_frame):
        sd.write_frame(f, views)


@pytest.mark.slow
def test_cli_stereo_end_to_end(scene, tmp_path: Path) -> None:
    import json

    from typer.testing import CliRunner

    from armtrack.cli import app

    rig, views = scene
    root = tmp_path / "scene"
    _scene_folder(root, rig, [views, views])
    cfg = tmp_path / "stereo.yaml"
    cfg.write_text("scale: 1.0\n")
    runner = CliRunner()
    res = runner.invoke(app, ["stereo", str(root), "--config", str(cfg)])
    assert res.exit_code == 0, res.output
    clouds = root / "clouds"
    assert sorted(p.name for p in clouds.glob("*.ply")) == ["000000.ply", "000001.ply"]
    q = json.loads((clouds / "quality.json").read_text())
    assert set(q["frames"]) == {"0", "1"} and q["failed"] == {}
    assert q["frames"]["0"]["completeness"] > 0.5 and q["overall"]["median_mm"] < 30
    assert (clouds / "stereo_config.yaml").is_file()
    # a re-run skips finished frames
    mtime = (clouds / "000000.ply").stat().st_mtime_ns
    res = runner.invoke(app, ["stereo", str(root), "--config", str(cfg), "--frames", "0:1"])
    assert res.exit_code == 0 and "1 skipped" in res.output, res.output
    assert (clouds / "000000.ply").stat().st_mtime_ns == mtime
    # a missing image: that frame fails, the run goes on, the exit status says so
    (root / "images" / "cam1" / "000001.png").unlink()
    res = runner.invoke(
        app, ["stereo", str(root), "-o", str(tmp_path / "c2"), "--config", str(cfg)]
    )
    assert res.exit_code == 1
    assert "000001.png" in res.output and (tmp_path / "c2" / "000000.ply").is_file()
    # a bad config key is refused, naming the key
    cfg.write_text("scal: 1.0\n")
    res = runner.invoke(app, ["stereo", str(root), "--config", str(cfg)])
    assert res.exit_code == 2 and "scal" in res.output


def _wide_pair_rig(baseline_mm: float, width: int = 320) -> Rig:
    """Three parallel cameras 2 m from the arm, the pair (a, b) ``baseline_mm`` apart."""
    kw = {"fx": width * 1.25, "width": width, "height": width * 3 // 4}

    def cam(name: str, x: float) -> Camera:
        return Camera.look_at(name, eye_mm=(x, 2200.0, 350.0), target_mm=(x, 0.0, -150.0), **kw)

    cams = [cam("a", 200.0 + baseline_mm / 2), cam("b", 200.0 - baseline_mm / 2), cam("c", 200.0)]
    return Rig(cams, pairs=(("a", "b"), ("c", "b")))


def test_a_disparity_range_wider_than_the_image_is_refused_up_front() -> None:
    # regression: a 1783 mm baseline at 320 px crashed cv2.StereoSGBM ("Failed to allocate
    # 18446744073708432093 bytes") instead of saying what was wrong with the rig
    rig = _wide_pair_rig(1783.0)
    with pytest.raises(StereoError) as info:
        stereo_mod.rig_pairs(rig, StereoConfig())
    msg = str(info.value)
    assert "\n" not in msg and "pair (a, b)" in msg and "baseline 1783 mm" in msg
    best = int(msg.split(" px) is about ")[1].split(" mm")[0])
    assert 100 < best < 1783
    # the baseline it proposes does work at that resolution and depth range
    stereo_mod.rig_pairs(_wide_pair_rig(best * 0.9), StereoConfig())
    calib = calibrate_pair(rig["a"], rig["b"], scale=0.5)
    img = np.zeros((240, 320, 3), np.uint8)
    with pytest.raises(StereoError, match="pair"):  # match_pair says the same on its own
        match_pair(img, img, calib, StereoConfig())


def test_cli_stereo_refuses_a_rig_it_cannot_match_in_one_line(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from armtrack.cli import app
    from armtrack.tracker.sensing.cameras import write_calibration
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    rig = _wide_pair_rig(1783.0)
    root = tmp_path / "scene"
    sd = SceneDir(root)
    root.mkdir()
    write_calibration(rig, sd.calibration_yaml)
    img = np.zeros((240, 320, 3), np.uint8)
    for cam in rig.names:
        (root / "images" / cam).mkdir(parents=True)
        cv2.imwrite(str(root / "images" / cam / "000000.png"), img)
    res = CliRunner().invoke(app, ["stereo", str(root), "-o", str(tmp_path / "c")])
    assert res.exit_code == 2, res.output
    assert "pair (a, b)" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize(
    ("overrides", "key"),
    [(["roi_max_mm=[.inf, 1100, 800]"], "roi_max_mm.0"), (["voxel_mm=.nan"], "voxel_mm")],
)
def test_non_finite_stereo_values_are_refused(overrides: list[str], key: str) -> None:
    # regression: an infinite region of interest or a NaN voxel size passed validation
    with pytest.raises(ConfigError, match=rf"{key}: Input should be a finite number"):
        load_config(StereoConfig, {}, overrides)


def test_ply_round_trip_of_an_empty_cloud(tmp_path: Path) -> None:
    """A frame with nothing in view writes a PLY of no points (open3d alone refuses to) and
    reads back as empty arrays."""
    z = np.zeros((0, 3), np.float32)
    path = tmp_path / "empty.ply"
    write_ply(FusedCloud(z, z, np.zeros((0, 3), np.uint8), {}), str(path))
    pts, nrm, col = read_ply(str(path))
    assert pts.shape == nrm.shape == col.shape == (0, 3)
    assert [p.name for p in tmp_path.iterdir()] == ["empty.ply"]
