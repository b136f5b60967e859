"""Viewers of tracked upper-body runs: the projection, the overlay video read back with OpenCV,
the rerun recording read back with rerun's own reader, atomic writes, ``write_viewers`` and the
CLI.

The run folders are made by hand (no rendering, no stereo): a 2-camera scene folder of flat grey
images with a ``calibration.yaml`` and a ``truth.json``, and runs of 3 frames (frame 1 with no
pose) whose ``poses.json`` holds the tracker's own records (:class:`UpperFramePose`).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from armtrack.cli import app
from armtrack.config import config_to_dict
from armtrack.errors import InputError
from armtrack.fileio import write_json
from armtrack.tracker.fitting.upper_body import UpperBodySizes
from armtrack.tracker.fitting.upper_kinematics import UpperBodyParams, forward_upper_body
from armtrack.tracker.fitting.upper_track import UpperFramePose
from armtrack.tracker.sensing.cameras import Camera, Rig, write_calibration
from armtrack.tracker.stages.body_clouds import write_points
from armtrack.tracker.stages.upper_track import UPPER_POSES_FORMAT
from armtrack.tracker.synthetic.scene_dir import SceneDir
from armtrack.tracker.viewers import (
    overlay,
    read_run,
    recording,
    write_overlay,
    write_recording,
    write_viewers,
)
from armtrack.tracker.viewers.overlay import draw_body, project_points

F64 = torch.float64
NAN = math.nan
SIZES = UpperBodySizes()
FRAMES = (0, 1, 2)
NO_POSE = 1
W, H = 160, 120


def params(k: int, bend: float) -> UpperBodyParams:
    """Frame ``k``'s pose: upright, facing the cameras (+Y), arms raised a little."""
    R = Rotation.from_euler("z", 90.0, degrees=True) * Rotation.from_euler("x", 90.0, degrees=True)
    q = torch.tensor(Rotation.from_euler("z", -60.0 + 5 * k, degrees=True).as_quat(), dtype=F64)
    q = torch.stack((q[[3, 0, 1, 2]],) * 2)
    return UpperBodyParams(
        torch.tensor(R.as_rotvec(), dtype=F64),
        torch.tensor([0.0, 0.0, 200.0], dtype=F64),
        q,
        torch.deg2rad(torch.tensor([bend + 10 * k, 40.0], dtype=F64)),
        torch.zeros(2, dtype=F64),
    )


def record(frame: int, p: UpperBodyParams | None) -> dict:
    def tup(t: torch.Tensor) -> tuple:
        return tuple(float(x) for x in t.reshape(-1))

    if p is None:
        nan3 = (NAN,) * 3
        vals = (nan3, nan3, ((NAN,) * 4,) * 2, (NAN, NAN), (NAN, NAN), (nan3,) * 6)
        status = "no_data"
    else:
        joints = forward_upper_body(p, SIZES).joints_mm
        vals = (
            tup(p.thorax_rotvec),
            tup(p.thorax_translation_mm),
            (tup(p.shoulder_q[0]), tup(p.shoulder_q[1])),
            tup(torch.rad2deg(p.elbow_rad)),
            tup(torch.rad2deg(p.pronation_rad)),
            tuple(tup(j) for j in joints),
        )
        status = "ok"
    return UpperFramePose(
        frame, status, "warm", *vals, 0.1, {}, 0.0, (NAN, NAN), 100, 1, 1, 0.01
    ).to_dict()


def truth_record(frame: int, p: UpperBodyParams) -> dict:
    pose = forward_upper_body(p, SIZES)
    arm = {}
    for s in (0, 1):
        arm[s] = {
            "shoulder_quaternion_wxyz": p.shoulder_q[s].tolist(),
            "elbow_flexion_deg": float(torch.rad2deg(p.elbow_rad[s])),
            "pronation_deg": 0.0,
            **{
                k: getattr(pose, k)[s].tolist()
                for k in ("shoulder_mm", "elbow_mm", "wrist_mm", "hand_mm")
            },
        }
    return {
        "frame": frame,
        **arm[0],
        "T_world_thorax": pose.T_world_thorax.tolist(),
        "left_arm": arm[1],
    }


def camera(name: str, x: float) -> Camera:
    return Camera.look_at(name, (x, 2500.0, 200.0), (0.0, 0.0, 0.0), fx=150.0, width=W, height=H)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """``(scene, with, without)``: the scene folder and two run folders (module docstring)."""
    root = tmp_path_factory.mktemp("viewers")
    scene = root / "scene"
    sd = SceneDir(scene)
    rig = Rig((camera("cam0", -200.0), camera("cam1", 200.0)), (("cam0", "cam1"),))
    scene.mkdir()
    write_calibration(rig, sd.calibration_yaml)
    for cam in rig.names:
        for f in FRAMES:
            sd.image_path(cam, f).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(sd.image_path(cam, f)), np.full((H, W, 3), 60 + 40 * f, np.uint8))
    sd.write_truth([truth_record(f, params(f, 80.0)) for f in FRAMES], fps=10.0)
    clouds = root / "compare" / "clouds"
    clouds.mkdir(parents=True)
    for f in (0, 2):
        write_points(clouds / f"{f:06d}.ply", np.random.default_rng(f).normal(0, 100, (50, 3)))
    out = []
    for name, bend in (("with", 80.0), ("without", -30.0)):
        run = root / "compare" / name
        run.mkdir()
        write_json(
            run / "poses.json",
            {
                "format": UPPER_POSES_FORMAT,
                "version": 1,
                "scene": "scene",  # relative: found beside the run's parent folders
                "use_limits": name == "with",
                "sizes": config_to_dict(SIZES),
                "frames": [record(f, None if f == NO_POSE else params(f, bend)) for f in FRAMES],
            },
        )
        write_json(run / "metrics.json", {"inverted": {"count": 0, "frames": 2, "rate": 0.0}})
        out.append(run)
    return scene, out[0], out[1]


def test_projected_point_lands_on_its_pixel() -> None:
    cam = Camera.look_at("c", (0.0, 2000.0, 0.0), (0.0, 0.0, 0.0), fx=500.0, width=W, height=H)
    # camera x = world −X, camera y = world −Z, 2000 mm deep: u = cx − 500·100/2000, v = cy − …
    uv, front = project_points(cam, np.array([[100.0, 0.0, 50.0], [0.0, 3000.0, 0.0]]))
    np.testing.assert_allclose(uv[0], [79.5 - 25.0, 59.5 - 12.5], atol=1e-9)
    assert front.tolist() == [True, False]  # the second point is behind the camera
    R = cam.T_cam_world[:3, :3]
    cv_uv, _ = cv2.projectPoints(
        np.array([[100.0, 0.0, 50.0]]), cv2.Rodrigues(R)[0], cam.T_cam_world[:3, 3], cam.K, cam.dist
    )
    np.testing.assert_allclose(uv[0], cv_uv.reshape(2), atol=1e-6)


def test_read_run_poses_the_body_again(runs: tuple[Path, Path, Path]) -> None:
    scene, run_with, _ = runs
    run = read_run(run_with)
    assert run.scene_dir == scene and run.clouds_dir == run_with.parent / "clouds"
    assert run.frames == FRAMES and sorted(run.body) == [0, 2] and run.status[1] == "no_data"
    assert run.label == "with" and run.fps == 10.0 and run.inverted_rate() == 0.0
    b = run.body[2]
    pose = forward_upper_body(params(2, 80.0), SIZES)
    np.testing.assert_allclose(b.joints_mm, pose.joints_mm.numpy(), atol=1e-6)
    np.testing.assert_allclose(b.cap_a[3], pose.shoulder_mm[0].numpy(), atol=1e-6)  # upper arm
    assert run.cloud(0).shape == (50, 3) and run.cloud(1) is None
    with pytest.raises(InputError, match=r"calibration\.yaml"):
        read_run(run_with, scene_dir=run_with)


def test_draw_body_puts_each_joint_on_its_pixel(runs: tuple[Path, Path, Path]) -> None:
    scene, run_with, _ = runs
    run = read_run(run_with)
    cam = SceneDir(scene).rig()["cam1"]
    img = draw_body(np.zeros((H, W, 3), np.uint8), cam, run.body[0])
    uv, _ = project_points(cam, run.body[0].joints_mm[3:])  # the left arm's, drawn last
    for u, v in uv.round().astype(int):
        assert img[v, u].min() == 255, (u, v)
    assert (img.sum(-1) > 0).mean() > 0.05  # the silhouettes are filled


def test_overlay_video_reads_back_frame_by_frame(
    runs: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    _, run_with, run_without = runs
    out = tmp_path / "fit.mp4"
    write_overlay([read_run(run_with), read_run(run_without)], out, camera="cam1", scale=1.0)
    cap = cv2.VideoCapture(str(out))
    frames = []
    while (got := cap.read())[0]:
        frames.append(got[1])
    assert len(frames) == len(FRAMES)
    assert frames[0].shape == (H, 2 * W, 3)
    assert abs(cap.get(cv2.CAP_PROP_FPS) - 10.0) < 1e-6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit.mp4"]  # no temporary left


def test_a_failed_overlay_leaves_no_video(
    runs: tuple[Path, Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _, run_with, _ = runs
    calls = []

    def failing(*args: object) -> np.ndarray:
        calls.append(1)
        if len(calls) == 2:
            raise OSError("disk full")
        return np.zeros((H // 2, W // 2, 3), np.uint8)

    monkeypatch.setattr(overlay, "render_panel", failing)
    with pytest.raises(OSError, match="disk full"):
        write_overlay([read_run(run_with)], tmp_path / "fit.mp4")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="not in the rig"):
        write_overlay([read_run(run_with)], tmp_path / "fit.mp4", camera="nope")


def _entities(path: Path) -> dict[str, int]:
    """Entity path → rows logged, read back with rerun's own reader."""
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for c in RrdReader(path).stream().to_chunks():
        rows[str(c.entity_path)] = rows.get(str(c.entity_path), 0) + c.num_rows
    return rows


def test_recording_reads_back_with_the_expected_entities(
    runs: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    _, run_with, run_without = runs
    out = write_recording([read_run(run_with), read_run(run_without)], tmp_path / "run.rrd")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd"]
    rows = _entities(out)
    for cam in ("cam0", "cam1"):
        assert rows[f"/world/cameras/{cam}"] == 1  # the static pose
        assert rows[f"/world/cameras/{cam}/image"] == 1 + len(FRAMES)  # pinhole + an image a frame
    assert rows["/world/cloud"] == 2  # the cached clouds only
    assert rows["/world/truth/joints"] == len(FRAMES)
    for name in ("with", "without"):
        for part in ("joints", "skeleton", "capsules", "torso", "hands"):
            assert rows[f"/world/{name}/{part}"] == len(FRAMES)  # 2 poses + a clear
        assert rows[f"/plots/elbow_flexion/{name}/right"] == 2


def test_recording_logs_into_a_memory_sink(runs: tuple[Path, Path, Path]) -> None:
    import rerun as rr

    rec = rr.RecordingStream("armtrack-test")
    mem = rec.memory_recording()
    assert recording.log_runs(rec, [read_run(runs[1])], jpeg_quality=None) == list(FRAMES)
    rec.flush()
    assert len(mem.drain_as_bytes()) > 1000


def test_a_failed_recording_leaves_no_file(
    runs: tuple[Path, Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def failing(rec: object, *args: object, **kw: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(recording, "log_runs", failing)
    with pytest.raises(OSError, match="disk full"):
        write_recording([read_run(runs[1])], tmp_path / "run.rrd")
    assert list(tmp_path.iterdir()) == []


def test_write_viewers_and_the_cli(runs: tuple[Path, Path, Path], tmp_path: Path) -> None:
    _, run_with, run_without = runs
    video, rrd = write_viewers(run_with, run_without, tmp_path / "demo")
    assert video.name == "inverted_arm.mp4" and rrd.name == "inverted_arm.rrd"
    assert video.stat().st_size > 0 and "/world/with_limits/joints" in _entities(rrd)
    cli = CliRunner()
    res = cli.invoke(app, ["overlay", str(run_with), str(run_without), "-o", str(tmp_path / "a.mp4"),
                           "--label", "on", "--label", "off", "--fps", "5"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert cv2.VideoCapture(str(tmp_path / "a.mp4")).get(cv2.CAP_PROP_FPS) == 5.0
    res = cli.invoke(app, ["view", str(run_with), "-o", str(tmp_path / "b.rrd"), "--png"])
    assert res.exit_code == 0, res.output
    assert "/world/with/joints" in _entities(tmp_path / "b.rrd")
    res = cli.invoke(app, ["overlay", str(run_with), "-o", str(tmp_path / "c.mp4"), "--label", "x",
                           "--label", "y"])  # fmt: skip
    assert res.exit_code != 0 and "one per run" in res.output
    res = cli.invoke(app, ["view", str(tmp_path / "nowhere"), "-o", str(tmp_path / "d.rrd")])
    assert res.exit_code != 0 and "not found" in res.output
