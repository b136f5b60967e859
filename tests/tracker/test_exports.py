"""Exports of upper-body poses: each format read back by the project's readers (TRC and C3D
markers, BVH forward kinematics, MOT angles), the conventions pinned, the CLI, and bad input.

The poses.json is built by hand from a few :class:`UpperBodyParams` with the tracker's own
record (:class:`UpperFramePose`), as :func:`track_upper_scene` writes it: no rendering, no
stereo.
"""

from __future__ import annotations

import json
import logging
import math
import struct
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from armtrack.cli import app
from armtrack.config import config_to_dict
from armtrack.errors import InputError
from armtrack.fileio import write_json
from armtrack.limits.io import read_c3d_points, read_markers
from armtrack.limits.io.bvh import bvh_forward_kinematics, parse_bvh, read_bvh_markers
from armtrack.limits.io.trc import read_trc_points
from armtrack.limits.rotations import compose_swing_twist, decompose_swing_twist
from armtrack.tracker.exports import (
    TRC_MARKERS,
    export_poses,
    isb_shoulder_angles,
    read_mot,
    read_upper_poses,
)
from armtrack.tracker.exports.upper import UP_AXES, UPRIGHT_THORAX
from armtrack.tracker.fitting.upper_body import UpperBodySizes
from armtrack.tracker.fitting.upper_kinematics import (
    JOINT_NAMES,
    UpperBodyParams,
    forward_upper_body,
)
from armtrack.tracker.fitting.upper_track import UpperFramePose
from armtrack.tracker.stages.upper_track import UPPER_POSES_FORMAT

F64 = torch.float64
SIZES = UpperBodySizes(upper_arm_length_mm=312.0, forearm_length_mm=251.0, hand_length_mm=176.0)
NAN = math.nan
#: Frames of the hand-made sequence; frame 12 is no_data with no pose, 14 no_data carrying 13's.
FRAMES = (10, 11, 12, 13, 14, 15)
NO_POSE, CARRIED = 12, 14


def frame_params(k: int) -> UpperBodyParams:
    """A pose per index ``k``: an upright thorax turning (heading through ±180°), both arms
    moving through elevation, plane, twist, flexion and pronation."""
    heading = 150.0 + 15.0 * k  # crosses 180° at k = 2
    R = (
        Rotation.from_euler("z", heading, degrees=True)
        * Rotation.from_matrix(UPRIGHT_THORAX["z"])
        * Rotation.from_euler("ZX", [5.0 - k, 3.0 * k], degrees=True)
    )
    q = compose_swing_twist(
        torch.tensor([30.0 + 12 * k, 70.0 - 5 * k], dtype=F64),
        torch.tensor([20.0 + 10 * k, 100.0 - 8 * k], dtype=F64),
        torch.tensor([10.0 - 7 * k, -25.0 + 4 * k], dtype=F64),
    )
    return UpperBodyParams(
        torch.tensor(R.as_rotvec(), dtype=F64),
        torch.tensor([100.0 + 20 * k, -300.0 + 5 * k, 1400.0 - 3 * k], dtype=F64),
        q,
        torch.deg2rad(torch.tensor([60.0 + 9 * k, 15.0 + 11 * k], dtype=F64)),
        torch.deg2rad(torch.tensor([20.0 - 12 * k, -35.0 + 6 * k], dtype=F64)),
    )


def record(frame: int, params: UpperBodyParams | None, status: str = "ok") -> dict:
    """The frame's entry of poses.json, as the tracker records it."""
    if params is None:
        q = ((NAN,) * 4,) * 2
        pose = UpperFramePose(
            frame,
            status,
            "carry",
            (NAN,) * 3,
            (NAN,) * 3,
            q,
            (NAN, NAN),
            (NAN, NAN),
            ((NAN,) * 3,) * 6,
            NAN,
            {},
            NAN,
            (NAN, NAN),
            12,
            0,
            0,
            0.0,
        )
        return pose.to_dict()

    def tup(t: torch.Tensor) -> tuple:
        return tuple(float(x) for x in t.reshape(-1))

    joints = forward_upper_body(params, SIZES).joints_mm
    return UpperFramePose(
        frame=frame,
        status=status,
        init="warm",
        thorax_rotvec_rad=tup(params.thorax_rotvec),
        thorax_translation_mm=tup(params.thorax_translation_mm),
        shoulder_quaternion_wxyz=(tup(params.shoulder_q[0]), tup(params.shoulder_q[1])),
        elbow_flexion_deg=tup(torch.rad2deg(params.elbow_rad)),
        pronation_deg=tup(torch.rad2deg(params.pronation_rad)),
        joints_mm=tuple(tup(j) for j in joints),
        objective=0.1,
        terms={"data": 0.1},
        unexplained=0.01,
        limit_field=(NAN, NAN),
        n_points=1000,
        starts=1,
        iterations=5,
        fit_time_s=0.01,
    ).to_dict()


def write_poses(folder: Path, *, scene: str | None = None, frames: tuple = FRAMES) -> Path:
    """A poses.json of ``frames`` (module docstring) in ``folder``."""
    recs = []
    for k, f in enumerate(frames):
        if f == NO_POSE:
            recs.append(record(f, None, "no_data"))
        elif f == CARRIED:
            recs.append(record(f, frame_params(k - 1), "no_data"))
        else:
            recs.append(record(f, frame_params(k)))
    path = folder / "poses.json"
    write_json(
        path,
        {
            "format": UPPER_POSES_FORMAT,
            "version": 1,
            "units": {"length": "mm", "angle": "deg", "rotvec": "rad", "time": "s"},
            "conventions": {},
            "scene": scene or str(folder / "no_scene_here"),
            "limits_model": None,
            "use_limits": False,
            "sizes": config_to_dict(SIZES),
            "timings_s": {},
            "frames": recs,
        },
    )
    return path


@pytest.fixture
def poses_json(tmp_path: Path) -> Path:
    return write_poses(tmp_path)


def expected(poses_json: Path) -> dict[str, np.ndarray]:
    """Per frame of FRAMES, recomputed from the file's fields: joints, IJ, hand tips, the
    posed flag (NaN rows where no pose), the thorax rotation, the parameters."""
    doc = json.loads(poses_json.read_text())
    n = len(doc["frames"])
    out = {
        "joints": np.full((n, 6, 3), NAN),
        "ij": np.full((n, 3), NAN),
        "tip": np.full((n, 2, 3), NAN),
        "R": np.full((n, 3, 3), NAN),
        "q": np.full((n, 2, 4), NAN),
        "el": np.full((n, 2), NAN),
        "pr": np.full((n, 2), NAN),
    }
    out["has"] = np.array([r["status"] != "no_data" for r in doc["frames"]])
    for i, r in enumerate(doc["frames"]):
        if not out["has"][i]:
            continue
        out["joints"][i] = [r["joints_mm"][k] for k in JOINT_NAMES]
        out["ij"][i] = r["thorax_translation_mm"]
        out["R"][i] = Rotation.from_rotvec(r["thorax_rotvec_rad"]).as_matrix()
        out["q"][i] = r["shoulder_quaternion_wxyz"]
        out["el"][i], out["pr"][i] = r["elbow_flexion_deg"], r["pronation_deg"]
        p = UpperBodyParams(
            *(
                torch.tensor(r[k], dtype=F64)
                for k in ("thorax_rotvec_rad", "thorax_translation_mm", "shoulder_quaternion_wxyz")
            ),
            torch.deg2rad(torch.tensor(r["elbow_flexion_deg"], dtype=F64)),
            torch.deg2rad(torch.tensor(r["pronation_deg"], dtype=F64)),
        )
        pose = forward_upper_body(p, SIZES)
        out["tip"][i] = (
            pose.wrist_mm + SIZES.hand_length_mm * pose.R_world_hand[..., :, 0]
        ).numpy()
    return out


def expected_markers(e: dict[str, np.ndarray]) -> np.ndarray:
    """The TRC / C3D markers of :func:`expected`, in TRC_MARKERS order: ``(F, 9, 3)`` mm."""
    j = e["joints"]
    return np.concatenate(
        (e["ij"][:, None], j[:, :3], e["tip"][:, :1], j[:, 3:], e["tip"][:, 1:]), axis=1
    )


def worst(a: np.ndarray, b: np.ndarray) -> str:
    d = np.abs(a - b)
    i = np.unravel_index(np.nanargmax(d), d.shape)
    return f"worst {d[i]:.3g} at {i}"


# ----------------------------------------------------------------------------------------- TRC


@pytest.mark.parametrize("units", ["mm", "m"])
def test_trc_round_trip_through_the_project_reader(poses_json: Path, units: str) -> None:
    res = export_poses(poses_json, "trc", units=units)
    assert res.path == poses_json.parent / "poses.trc" and res.missing == 2
    r = read_trc_points(res.path)
    e = expected(poses_json)
    assert r.labels == list(TRC_MARKERS) and r.rate_hz == 30.0 and r.source_units == units
    assert r.frame_numbers.tolist() == list(FRAMES)
    want = expected_markers(e)
    has = e["has"]
    assert np.isnan(r.points[~has]).all(), "frames without a pose must be empty cells"
    assert np.allclose(r.points[has], want[has], atol=1e-3), worst(r.points[has], want[has])


def test_trc_fills_absent_frame_numbers_with_empty_rows(tmp_path: Path) -> None:
    path = write_poses(tmp_path, frames=(0, 1, 4))
    r = read_trc_points(export_poses(path, "trc").path)
    assert r.frame_numbers.tolist() == [0, 1, 2, 3, 4]
    assert np.isnan(r.points[2:4]).all() and np.isfinite(r.points[[0, 1, 4]]).all()


# ----------------------------------------------------------------------------------------- C3D


@pytest.mark.parametrize("units", ["mm", "m"])
def test_c3d_round_trip_through_the_project_reader(poses_json: Path, units: str) -> None:
    res = export_poses(poses_json, "c3d", units=units)
    assert res.path == poses_json.parent / "poses.c3d" and res.missing == 2 and res.units == units
    r = read_c3d_points(res.path)
    e = expected(poses_json)
    assert r.labels == list(TRC_MARKERS) and r.rate_hz == 30.0 and r.source_units == units
    assert r.frame_numbers.tolist() == list(FRAMES)
    want, has = expected_markers(e), e["has"]
    assert np.isnan(r.points[~has]).all(), "frames without a pose must be missing points"
    assert np.allclose(r.points[has], want[has], atol=1e-3), worst(r.points[has], want[has])
    for side in ("right", "left"):  # the limits pipeline reads each arm under our names
        names = {k: f"{side}_{k}" for k in ("shoulder", "elbow", "wrist")}
        md = read_markers(res.path, markerset={"IJ": "IJ", side: names}, side=side)
        assert md.rate_hz == 30.0 and md.source_units == units and md.units == "mm"
        for ours, label in (("IJ", "IJ"), *names.items()):
            got, ref = md.markers[ours], want[:, TRC_MARKERS.index(label)]
            assert np.isnan(got[~has]).all() and np.allclose(got[has], ref[has], atol=1e-3), (
                f"{side} {ours}: {worst(got[has], ref[has])}"
            )


def test_convention_c3d_missing_points_are_zero_with_residual_minus_one(poses_json: Path) -> None:
    """Read from the raw bytes (ezc3d turns them into NaN): a frame without a pose holds
    (0, 0, 0) and residual −1; a posed frame residual 0; float samples, 1-based header frames."""
    data = export_poses(poses_json, "c3d").path.read_bytes()
    n_points, first, last = struct.unpack("<h2xhh", data[2:10])
    scale, start = struct.unpack("<fh", data[12:18])
    assert (n_points, first, last) == (len(TRC_MARKERS), FRAMES[0] + 1, FRAMES[-1] + 1)
    assert scale < 0, "expected float samples (a negative POINT:SCALE)"
    n = last - first + 1
    raw = np.frombuffer(data, "<f4", n * n_points * 4, (start - 1) * 512).reshape(n, n_points, 4)
    has = expected(poses_json)["has"]
    assert (raw[~has, :, :3] == 0).all() and (raw[~has, :, 3] == -1).all()
    assert (raw[has, :, 3] == 0).all() and (raw[has, :, :3] != 0).any(axis=-1).all()


@pytest.mark.parametrize(
    ("up", "units", "fps", "frames"),
    [("z", "mm", 30.0, FRAMES), ("y", "m", 29.97, FRAMES), ("z", "mm", 50.0, (0, 1, 4))],
)
def test_trc_and_c3d_agree_marker_for_marker(
    tmp_path: Path, up: str, units: str, fps: float, frames: tuple
) -> None:
    """Same labels, frame numbers (absent ones filled as missing), rate, gaps and positions."""
    path = write_poses(tmp_path, frames=frames)
    trc = read_trc_points(export_poses(path, "trc", fps=fps, up=up, units=units).path)
    c3d = read_c3d_points(export_poses(path, "c3d", fps=fps, up=up, units=units).path)
    assert c3d.labels == trc.labels == list(TRC_MARKERS)
    assert c3d.frame_numbers.tolist() == trc.frame_numbers.tolist()
    assert c3d.frame_numbers.tolist() == list(range(frames[0], frames[-1] + 1))
    assert c3d.rate_hz == pytest.approx(trc.rate_hz, rel=1e-6) and c3d.source_units == units
    gaps = np.isnan(trc.points)
    assert (np.isnan(c3d.points) == gaps).all() and gaps.any() and not gaps.all()
    d = np.abs(c3d.points - trc.points)[~gaps]
    assert d.max() < 1e-3, worst(c3d.points[~gaps], trc.points[~gaps])


def test_cli_writes_c3d(poses_json: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["export", str(poses_json), "--to", "c3d"])
    assert res.exit_code == 0, res.output
    out = poses_json.parent / "poses.c3d"
    assert f"wrote {out} (c3d, mm): 6 frame(s) at 30 fps" in res.output
    assert "2 without a pose" in res.output
    assert read_c3d_points(out).labels == list(TRC_MARKERS)
    new = poses_json.parent / "new" / "deeper"
    res = runner.invoke(
        app, ["export", str(poses_json), "--to", "C3D", "-o", str(new), "--fps", "100"]
    )
    assert res.exit_code == 0, res.output
    assert read_c3d_points(new / "poses.c3d").rate_hz == 100.0


def test_a_failed_c3d_write_leaves_no_file(
    poses_json: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ezc3d failing half way leaves the older export, no file in a fresh folder and no
    scratch; an output folder that cannot be made leaves nothing (and is a one-line error)."""
    import ezc3d

    out = export_poses(poses_json, "c3d").path
    before = out.read_bytes()
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))

    def failing(self: object, path: str, **kwargs: object) -> None:
        Path(path).write_bytes(before[: len(before) // 2])
        raise RuntimeError("disk full")

    monkeypatch.setattr(ezc3d.c3d, "write", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        export_poses(poses_json, "c3d")
    assert out.read_bytes() == before
    with pytest.raises(RuntimeError, match="disk full"):
        export_poses(poses_json, "c3d", poses_json.parent / "fresh")
    assert not (poses_json.parent / "fresh" / "poses.c3d").exists()
    assert list(scratch.iterdir()) == []
    monkeypatch.undo()
    blocker = poses_json.parent / "blocker"
    blocker.write_text("a file where the folder should be")
    res = CliRunner().invoke(
        app, ["export", str(poses_json), "--to", "c3d", "-o", str(blocker / "sub" / "x.c3d")]
    )
    assert res.exit_code == 2 and "error:" in res.output, res.output
    assert sorted(p.name for p in poses_json.parent.rglob("*") if p.is_file()) == [
        "blocker",
        "poses.c3d",
        "poses.json",
    ]


# ----------------------------------------------------------------------------------------- BVH


@pytest.mark.parametrize(("up", "units"), [("z", "mm"), ("y", "mm"), ("z", "m")])
def test_bvh_forward_kinematics_reproduces_the_joints(
    poses_json: Path, up: str, units: str, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING):
        res = export_poses(poses_json, "bvh", up=up, units=units)
    assert "repeat the last pose" in caplog.text
    skel = parse_bvh(res.path)
    assert skel.frame_time == pytest.approx(1 / 30, abs=1e-8) and len(skel.motion) == len(FRAMES)
    X = bvh_forward_kinematics(skel) * (1000.0 if units == "m" else 1.0)
    e = expected(poses_json)
    A = UP_AXES[up]
    held = np.array([0, 1, 1, 3, 3, 5])  # the frame each shows: no pose → the last pose before
    names = ["RightShoulder", "RightElbow", "RightWrist", "LeftShoulder", "LeftElbow", "LeftWrist"]
    got = X[:, [skel.names.index(n) for n in names]]
    want = e["joints"][held] @ A.T
    assert np.allclose(got, want, atol=1e-3), worst(got, want)
    tips = X[:, [skel.names.index("RightWrist_End"), skel.names.index("LeftWrist_End")]]
    assert np.allclose(tips, e["tip"][held] @ A.T, atol=1e-3), worst(tips, e["tip"][held] @ A.T)
    ij = X[:, skel.names.index("Thorax")]
    assert np.allclose(ij, e["ij"][held] @ A.T, atol=1e-3)


def test_convention_bvh_rest_pose_is_an_upright_t_pose(poses_json: Path) -> None:
    """All channels 0: thorax upright facing +X (Z up), arms straight out sideways."""
    skel = parse_bvh(export_poses(poses_json, "bvh").path)
    off = dict(zip(skel.names, skel.offsets, strict=True))
    assert np.allclose(off["RightElbow"], [0, -SIZES.upper_arm_length_mm, 0], atol=1e-6)
    assert np.allclose(off["LeftWrist"], [0, SIZES.forearm_length_mm, 0], atol=1e-6)
    assert np.allclose(off["RightWrist_End"], [0, -SIZES.hand_length_mm, 0], atol=1e-6)
    x, y, z = SIZES.right_shoulder_mm
    assert np.allclose(off["RightShoulder"], [x, -z, y], atol=1e-6)  # right is −Y, up is +Z
    assert all(c[-3:] == ["Zrotation", "Xrotation", "Yrotation"] for c in skel.channels if c)
    rot = skel.motion[:, 3:]  # unwrapped: the heading crossing ±180° does not jump by 360°
    assert np.abs(np.diff(rot, axis=0)).max() < 180.0


def test_bvh_reads_as_arm_markers(poses_json: Path) -> None:
    """The limits pipeline's BVH reader finds the right arm by its default joint name."""
    res = export_poses(poses_json, "bvh")
    md = read_bvh_markers(res.path, units="mm")
    e = expected(poses_json)
    assert np.allclose(md.markers["wrist"][0], e["joints"][0, 2], atol=1e-3)


# ----------------------------------------------------------------------------------------- MOT


def test_mot_round_trip_matches_angles_recomputed_from_the_poses(poses_json: Path) -> None:
    res = export_poses(poses_json, "mot", fps=50.0)
    t = read_mot(res.path)
    assert t.header["version"] == "1" and t.header["inDegrees"] == "yes"
    assert int(t.header["nRows"]) == 4 and int(t.header["nColumns"]) == len(t.columns) == 17
    e = expected(poses_json)
    has = e["has"]
    assert np.allclose(t.column("time"), np.array(FRAMES)[has] / 50.0)
    assert np.allclose(t.column("thorax_tz"), e["ij"][has, 2] / 1000.0, atol=1e-9)

    def same_angle(a: np.ndarray, b: np.ndarray, tol: float = 1e-4) -> bool:
        return bool(np.all(np.abs((np.asarray(a) - b + 180.0) % 360.0 - 180.0) < tol))

    tilt, lst, rot = (
        Rotation.from_matrix(UPRIGHT_THORAX["z"].T @ e["R"][has]).as_euler("ZXY", degrees=True).T
    )
    assert same_angle(t.column("thorax_tilt"), tilt) and same_angle(t.column("thorax_list"), lst)
    assert same_angle(t.column("thorax_rotation"), rot)
    for side, s in enumerate("rl"):
        elev, plane, twist = (
            v.numpy() for v in decompose_swing_twist(torch.tensor(e["q"][has, side]))
        )
        assert same_angle(t.column(f"shoulder_elv_angle_{s}"), plane)
        assert same_angle(t.column(f"shoulder_elv_{s}"), elev)
        assert same_angle(t.column(f"shoulder_rot_{s}"), -twist - plane)
        assert np.allclose(t.column(f"elbow_flexion_{s}"), e["el"][has, side], atol=1e-5)
        assert np.allclose(t.column(f"pro_sup_{s}"), e["pr"][has, side], atol=1e-5)


def test_mot_angles_do_not_depend_on_the_up_axis(poses_json: Path) -> None:
    """Thorax angles are from upright in the thorax's axes; only the translation turns."""
    z = read_mot(export_poses(poses_json, "mot", poses_json.parent / "z").path)
    y = read_mot(export_poses(poses_json, "mot", poses_json.parent / "y", up="y").path)
    t = [z.columns.index(c) for c in ("thorax_tx", "thorax_ty", "thorax_tz")]
    rest = [i for i in range(len(z.columns)) if i not in t]
    assert np.allclose(z.data[:, rest], y.data[:, rest], atol=1e-5)
    assert np.allclose(y.data[:, t], z.data[:, t] @ UP_AXES["y"].T, atol=1e-8)


@pytest.mark.parametrize(
    ("elev", "plane", "twist", "want"),
    [
        (90.0, 0.0, 0.0, (0.0, 90.0, 0.0)),  # abduction
        (90.0, 90.0, 0.0, (90.0, 90.0, -90.0)),  # flexion by the shortest swing: Y-X-Y axial −90
        (40.0, 0.0, -20.0, (0.0, 40.0, 20.0)),  # internal rotation (twist < 0) is positive
        (40.0, 30.0, -20.0, (30.0, 40.0, -10.0)),  # axial = −twist − plane
    ],
)
def test_convention_isb_shoulder_angles(elev: float, plane: float, twist: float, want) -> None:  # type: ignore[no-untyped-def]
    q = compose_swing_twist(torch.tensor(elev), torch.tensor(plane), torch.tensor(twist)).numpy()
    assert np.allclose(isb_shoulder_angles(q), want, atol=1e-9)
    assert np.allclose(isb_shoulder_angles(-q), want, atol=1e-9)  # the double cover


# ----------------------------------------------------------------------------- fps, CLI, errors


def test_fps_from_the_scene_truth_else_30(tmp_path: Path) -> None:
    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "truth.json").write_text(json.dumps({"fps": 20.0, "frames": []}))
    path = write_poses(tmp_path, scene=str(scene))
    assert read_upper_poses(path).fps == 20.0
    assert read_upper_poses(path, fps=60).fps == 60.0
    (scene / "truth.json").unlink()
    assert read_upper_poses(path).fps == 30.0
    with pytest.raises(InputError, match="--fps"):
        read_upper_poses(path, fps=0.0)


def test_cli_writes_each_format_beside_the_poses_or_into_a_new_folder(poses_json: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["export", str(poses_json), "--to", "trc"])
    assert res.exit_code == 0, res.output
    assert (poses_json.parent / "poses.trc").is_file() and "2 without a pose" in res.output
    new = poses_json.parent / "new" / "deeper"
    for to in ("bvh", "mot"):
        res = runner.invoke(app, ["export", str(poses_json), "--to", to, "-o", str(new)])
        assert res.exit_code == 0, res.output
        assert (new / f"poses.{to}").is_file()
    named = new / "walk.bvh"
    res = runner.invoke(app, ["export", str(poses_json), "--to", "bvh", "-o", str(named)])
    assert res.exit_code == 0 and named.is_file()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--to", "fbx"], "expected one of bvh, trc, c3d, mot"),
        (["--to", "c3d", "-o", "x.trc"], "does not match --to c3d"),
        (["--to", "c3d", "--units", "cm"], "--units"),
        (["--to", "bvh", "-o", "x.trc"], "does not match --to bvh"),
        (["--to", "bvh", "--up", "x"], "--up"),
        (["--to", "trc", "--units", "cm"], "--units"),
    ],
)
def test_cli_refuses_bad_options(poses_json: Path, args: list[str], message: str) -> None:
    res = CliRunner().invoke(app, ["export", str(poses_json), *args])
    assert res.exit_code == 2 and message in res.output, res.output


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"format": "something-else"}, "not an upper-body poses file"),
        ({"format": "armtrack-track-poses"}, "export takes upper-body poses"),
        ({"version": 2}, "version"),
        ({"frames": []}, "no frames"),
    ],
)
def test_cli_refuses_other_files(poses_json: Path, edit: dict, message: str) -> None:
    doc = json.loads(poses_json.read_text())
    doc.update(edit)
    poses_json.write_text(json.dumps(doc))
    res = CliRunner().invoke(app, ["export", str(poses_json), "--to", "bvh"])
    assert res.exit_code == 2 and message in res.output, res.output
    assert not (poses_json.parent / "poses.bvh").exists()


def test_refuses_poses_without_any_pose_or_with_edited_joints(tmp_path: Path) -> None:
    path = write_poses(tmp_path, frames=(NO_POSE,))
    with pytest.raises(InputError, match="no frame has a pose"):
        read_upper_poses(path)
    path = write_poses(tmp_path)
    doc = json.loads(path.read_text())
    doc["frames"][0]["joints_mm"]["right_wrist"][0] += 5.0
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="joints_mm differ by 5 mm"):
        read_upper_poses(path)
    with pytest.raises(InputError, match="file not found"):
        read_upper_poses(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="not JSON"):
        read_upper_poses(tmp_path / "bad.json")


@pytest.mark.parametrize("to", ["bvh", "trc", "mot"])
def test_a_failed_write_leaves_no_partial_file(
    poses_json: Path, to: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A writer that fails half way leaves neither the file nor its temporary, and an older
    export in place."""
    out = export_poses(poses_json, to).path
    before = out.read_bytes()
    module = __import__(f"armtrack.tracker.exports.{to}", fromlist=["format_value"])
    calls = {"n": 0}
    real = module.format_value

    def failing(v: float, decimals: int) -> str:
        calls["n"] += 1
        if calls["n"] > 40:
            raise OSError("disk full")
        return real(v, decimals)

    monkeypatch.setattr(module, "format_value", failing)
    with pytest.raises(OSError, match="disk full"):
        export_poses(poses_json, to)
    assert out.read_bytes() == before
    with pytest.raises(OSError, match="disk full"):
        export_poses(poses_json, to, poses_json.parent / "fresh")
    assert sorted(p.name for p in poses_json.parent.rglob("*") if p.is_file()) == sorted(
        ["poses.json", f"poses.{to}"]
    )
