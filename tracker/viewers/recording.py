"""A rerun recording (``.rrd``) of tracked upper-body runs, to scrub through in the rerun viewer.

:func:`log_runs` logs into a :class:`rerun.RecordingStream` on the timeline ``frame`` (a
sequence; ``time`` in seconds beside it), world mm, Z up (the scene's calibration):

* ``world/cameras/<cam>``: the camera's pose (``Transform3D``, camera → world) and, under
  ``…/image``, its ``Pinhole`` (OpenCV axes: x right, y down, z forward) and each frame's image
* ``world/cloud``: the frame's body cloud (``RUN/clouds`` or the comparison's shared
  ``RUN/../clouds``), when cached;
* ``world/<label>/``: per run the fitted body: ``joints`` (points, labelled with the joint
  names), ``skeleton`` (line strips: trunk, right arm, left arm to the hand tip), ``capsules``
  (girdle, neck, head, arm segments), ``torso`` (ellipsoid), ``hands`` (boxes around the hand
  slabs); ``plots/elbow_flexion/<label>/<side>`` the fitted flexion (negative: bent backwards);
* ``world/truth/``: the truth's joints and skeleton, when the scene has ``truth.json`` (labelled
  truth: for scoring by eye, never used by the fit).

:func:`write_recording` saves that to a file through a file sink: the recording goes to a
temporary file beside the output, renamed when complete, so a failed run leaves no
complete-looking ``.rrd``. No viewer is spawned; open the file with ``rerun FILE.rrd``.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from armtrack.errors import ArmtrackError
from armtrack.tracker.viewers.run import TrackedRun, first_scene, truth_joints

__all__ = ["entity_name", "log_runs", "write_recording"]

log = logging.getLogger(__name__)

_COLOURS = {"trunk": (200, 200, 200), "right": (232, 163, 61), "left": (61, 143, 232)}
_TRUTH = (80, 220, 80)
_CLOUD = (150, 150, 150)


def entity_name(label: str) -> str:
    """A run label as one entity-path part (letters, digits, ``_``, ``-``)."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", label).strip("_") or "run"


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """``(..., 4)`` unit quaternions (x, y, z, w) of rotation matrices ``(..., 3, 3)``."""
    import torch

    from armtrack.limits.rotations import matrix_to_quaternion

    q = matrix_to_quaternion(torch.as_tensor(np.asarray(R, dtype=np.float64))).numpy()  # wxyz
    return np.concatenate((q[..., 1:], q[..., :1]), -1)


def _z_to(u: np.ndarray) -> np.ndarray:
    """``(N, 4)`` quaternions (x, y, z, w) turning +Z onto the unit vectors ``u`` ``(N, 3)``."""
    z = np.array([0.0, 0.0, 1.0])
    q = np.concatenate((np.cross(z, u), 1.0 + u @ z[:, None]), -1)
    flip = q[:, 3] < 1e-9  # u = −Z: half a turn about X
    q[flip] = [1.0, 0.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _log_static(rec: Any, rig: Any) -> None:
    import rerun as rr

    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for cam in rig.cameras:
        path = f"world/cameras/{cam.name}"
        T = cam.T_world_cam
        rec.log(path, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
        rec.log(
            f"{path}/image",
            rr.Pinhole(
                image_from_camera=cam.K,
                resolution=[cam.width, cam.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=300.0,
            ),
            static=True,
        )


def _log_body(rec: Any, base: str, b: Any) -> None:
    import rerun as rr

    from armtrack.tracker.fitting.upper_kinematics import JOINT_NAMES

    rec.log(
        f"{base}/joints",
        rr.Points3D(b.joints_mm, radii=12.0, labels=list(JOINT_NAMES), colors=[255, 255, 255]),
    )
    sk = b.skeleton()
    rec.log(
        f"{base}/skeleton",
        rr.LineStrips3D(
            [sk[k] for k in ("trunk", "right", "left")],
            radii=5.0,
            colors=[_COLOURS[k] for k in ("trunk", "right", "left")],
        ),
    )
    axis = b.cap_b - b.cap_a
    length = np.linalg.norm(axis, axis=-1)
    u = np.where(length[:, None] > 1e-9, axis / np.maximum(length, 1e-9)[:, None], [0, 0, 1.0])
    groups = ("trunk", "trunk", "trunk", "right", "right", "left", "left")
    rec.log(
        f"{base}/capsules",
        rr.Capsules3D(
            lengths=length,
            radii=b.cap_r,
            translations=b.cap_a,
            quaternions=[rr.Quaternion(xyzw=q) for q in _z_to(u)],
            colors=[_COLOURS[g] for g in groups],
        ),
    )
    rec.log(
        f"{base}/torso",
        rr.Ellipsoids3D(
            centers=[b.torso_centre],
            half_sizes=[b.torso_axes],
            quaternions=[rr.Quaternion(xyzw=_quat_xyzw(b.torso_R))],
            colors=[_COLOURS["trunk"]],
        ),
    )
    hl, hw, hr = b.hand_half
    rec.log(
        f"{base}/hands",
        rr.Boxes3D(
            centers=b.hand_centre,
            half_sizes=[[hl + hr, hr, hw + hr]] * 2,
            quaternions=[rr.Quaternion(xyzw=q) for q in _quat_xyzw(b.hand_R)],
            colors=[_COLOURS["right"], _COLOURS["left"]],
        ),
    )


def _image(path: Path, jpeg_quality: int | None) -> Any:
    import cv2
    import rerun as rr

    if jpeg_quality is None:
        return rr.EncodedImage(contents=path.read_bytes(), media_type="image/png")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    ok, buf = (
        (False, None)
        if img is None
        else cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    )
    if not ok:
        raise ArmtrackError(f"{path}: not a readable image; render the scene again")
    return rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")


def log_runs(
    rec: Any,
    runs: Sequence[TrackedRun],
    *,
    fps: float | None = None,
    jpeg_quality: int | None = 85,
) -> list[int]:
    """Log ``runs`` (the same scene, e.g. with and without limits) into the recording stream
    ``rec`` (module docstring); the images and clouds are the first run's.

    Args:
        fps: the ``time`` timeline's rate, Hz (default: the first run's).
        jpeg_quality: the images' JPEG quality (1-100), or ``None`` to log the PNGs as they are.

    Returns:
        The frames logged (the union of the runs' frames, increasing).

    Raises:
        InputError: no runs, or a first run whose scene folder was not found.
    """
    import rerun as rr

    sd, rig = first_scene(runs, "record")
    first = runs[0]
    rate = fps if fps is not None else first.fps
    _log_static(rec, rig)
    truth = truth_joints(first)
    names = [(r, entity_name(r.label)) for r in runs]
    frames = sorted({f for r in runs for f in r.frames})
    for f in frames:
        rec.set_time("frame", sequence=f)
        rec.set_time("time", duration=f / rate)
        for cam in rig.cameras:
            png = sd.image_path(cam.name, f)
            if png.is_file():
                rec.log(f"world/cameras/{cam.name}/image", _image(png, jpeg_quality))
        cloud = first.cloud(f)
        if cloud is not None:
            rec.log("world/cloud", rr.Points3D(cloud, radii=2.0, colors=[_CLOUD]))
        for run, name in names:
            b = run.body.get(f)
            if b is None:
                for part in ("joints", "skeleton", "capsules", "torso", "hands"):
                    rec.log(f"world/{name}/{part}", rr.Clear(recursive=False))
                continue
            _log_body(rec, f"world/{name}", b)
            for side, v in zip(("right", "left"), run.elbow_deg[f], strict=True):
                rec.log(f"plots/elbow_flexion/{name}/{side}", rr.Scalars(float(v)))
        if f in truth:
            j = truth[f]
            rec.log(
                "world/truth/joints",
                rr.Points3D(j, radii=10.0, colors=[_TRUTH], labels=["truth"] * len(j)),
            )
            rec.log(
                "world/truth/skeleton",
                rr.LineStrips3D([j[[0, 3]], j[0:3], j[3:6]], radii=3.0, colors=[_TRUTH]),
            )
    return frames


def write_recording(
    runs: Sequence[TrackedRun],
    out: str | Path,
    *,
    fps: float | None = None,
    jpeg_quality: int | None = 85,
) -> Path:
    """Write ``runs`` as a rerun recording file ``out`` (module docstring; ``fps`` and
    ``jpeg_quality`` as :func:`log_runs`).

    Returns:
        ``out`` as a :class:`Path`.

    Raises:
        ArmtrackError: what :func:`log_runs` raises; the file could not be written.
    """
    import rerun as rr

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        tmp = tmp_dir / "recording.rrd"
        rec = rr.RecordingStream("armtrack", recording_id=out.stem)
        try:
            rec.save(tmp)
            log_runs(rec, runs, fps=fps, jpeg_quality=jpeg_quality)
        finally:
            rec.flush()
            rec.disconnect()
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise ArmtrackError(f"{out}: rerun wrote no data; check the disk and rerun-sdk")
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    log.info("wrote %s (%d run(s))", out, len(runs))
    return out
