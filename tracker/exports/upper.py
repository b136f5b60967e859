"""An upper-body ``poses.json`` read for export: checked, posed again, in the axes asked.

:func:`read_upper_poses` reads what :func:`armtrack.tracker.stages.upper_track.track_upper_scene`
writes (format ``armtrack-upper-body-poses``, version 1) into :class:`UpperPoses`: per frame the
thorax pose, the arm angles, the file's joints and the segment frames posed again by
:func:`armtrack.tracker.fitting.upper_kinematics.forward_upper_body` with the file's sizes (the
two must agree). A frame **has a pose** when its status is not ``no_data`` and its values are
numbers: the tracker carries the last pose into a ``no_data`` frame (or has none yet), which is
not a measurement, so the writers treat it as missing.

Axes: the world of the scene's calibration (Z up, mm), or with ``up="y"`` that world turned so
that Y is up, ``(x, y, z) → (x, z, −y)`` (the axes BVH tools and OpenSim expect). poses.json has
no frame rate: ``fps`` is given, or the scene folder's ``truth.json`` ``fps``, or 30.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from armtrack.errors import InputError

__all__ = [
    "DEFAULT_FPS",
    "LENGTH_UNITS",
    "UPRIGHT_THORAX",
    "UP_AXES",
    "UpperPoses",
    "format_value",
    "length_scale",
    "read_upper_poses",
]

log = logging.getLogger(__name__)

#: Frame rate when neither ``fps`` nor the scene's ``truth.json`` gives one, Hz.
DEFAULT_FPS = 30.0
#: Length units the writers write, as units per millimetre, with the decimals kept (1e-6 mm).
LENGTH_UNITS = {"mm": (1.0, 6), "m": (1e-3, 9)}
#: World axes of the exports: the scene's (``"z"`` up) or turned so that Y is up (``"y"``).
UP_AXES = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),  # (x, z, −y)
}
#: ``R_world_thorax`` of an upright thorax facing world +X, per up axis (the rest pose of the
#: exports): thorax X forward, Y up, Z right.
UPRIGHT_THORAX = {
    "z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),  # Rx(90°)
    "y": np.eye(3),
}


@dataclass(frozen=True)
class UpperPoses:
    """An upper-body sequence ready to export: ``F`` frames in file order, sides right then
    left, world axes of ``up``, lengths in mm; rows without a pose are NaN.

    Attributes:
        source: the poses.json read.
        frames: ``(F,)`` int64 frame numbers, increasing (time = frame / fps).
        status: the tracker's status per frame (ok, reinit, lost, no_data).
        has_pose: ``(F,)`` bool, the frames the writers export (module docstring).
        fps: frames per second; ``fps_source`` says where it came from.
        sizes: the fitted :class:`armtrack.tracker.fitting.upper_body.UpperBodySizes`.
        up: ``"z"`` or ``"y"`` (:data:`UP_AXES`).
        R_world_thorax: ``(F, 3, 3)``; ``thorax_mm``: ``(F, 3)`` IJ.
        shoulder_q: ``(F, 2, 4)`` unit quaternions (w, x, y, z) in the ISB thorax frame, the
            right-arm convention (the left arm mirrored across the sagittal plane).
        elbow_deg, pronation_deg: ``(F, 2)`` elbow flexion, pronation (+) / supination (−).
        joints_mm: ``(F, 6, 3)`` the file's joints in :data:`JOINT_NAMES` order.
        hand_tip_mm: ``(F, 2, 3)`` wrist + hand length along the hand's x.
        R_world_upper, R_world_fore, R_world_hand: ``(F, 2, 3, 3)`` segment frames (x along the
            segment; the left arm's are the physical ones), as
            :class:`armtrack.tracker.fitting.upper_kinematics.UpperBodyPose`.
    """

    source: Path
    frames: np.ndarray
    status: tuple[str, ...]
    has_pose: np.ndarray
    fps: float
    fps_source: str
    sizes: Any
    up: str
    R_world_thorax: np.ndarray
    thorax_mm: np.ndarray
    shoulder_q: np.ndarray
    elbow_deg: np.ndarray
    pronation_deg: np.ndarray
    joints_mm: np.ndarray
    hand_tip_mm: np.ndarray
    R_world_upper: np.ndarray
    R_world_fore: np.ndarray
    R_world_hand: np.ndarray

    @property
    def n_missing(self) -> int:
        """Frames without a pose."""
        return int((~self.has_pose).sum())


def length_scale(units: str) -> tuple[float, int]:
    """``(units per mm, decimals)`` of a length unit of :data:`LENGTH_UNITS`.

    Raises:
        InputError: another unit.
    """
    if units not in LENGTH_UNITS:
        raise InputError(f"--units: expected one of {', '.join(LENGTH_UNITS)}, got {units!r}")
    return LENGTH_UNITS[units]


def format_value(v: float, decimals: int) -> str:
    """A number with fixed ``decimals`` (``""`` for NaN: an empty cell), no ``-0``."""
    if not math.isfinite(v):
        return ""
    s = f"{v:.{decimals}f}"
    return s[1:] if s.startswith("-") and not s.strip("-0.") else s


def _load(path: Path) -> tuple[Path, dict[str, Any]]:
    """The poses file's JSON (a folder: its ``poses.json``), checked for format and version."""
    from armtrack.tracker.fitting.sequence import POSES_FORMAT
    from armtrack.tracker.stages.upper_track import UPPER_POSES_FORMAT

    if path.is_dir():
        path = path / "poses.json"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(
            f"{path}: file not found; pass the poses.json that armtrack track wrote"
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(
            f"{path}: not JSON ({err}); pass the poses.json that armtrack track writes"
        ) from None
    fmt = doc.get("format") if isinstance(doc, dict) else None
    if fmt == POSES_FORMAT:
        raise InputError(
            f"{path}: single-arm poses (format {POSES_FORMAT!r}); export takes upper-body poses "
            f"({UPPER_POSES_FORMAT!r}): track the scene with armtrack track --body upper"
        )
    if fmt != UPPER_POSES_FORMAT:
        raise InputError(
            f"{path}: not an upper-body poses file (format {fmt!r}, expected "
            f"{UPPER_POSES_FORMAT!r}); pass the poses.json that armtrack track --body upper writes"
        )
    if doc.get("version") != 1:
        raise InputError(
            f"{path}: poses version {doc.get('version')!r}; this armtrack reads version 1: "
            "track again with this version"
        )
    if not isinstance(doc.get("frames"), list) or not doc["frames"]:
        raise InputError(f"{path}: no frames; track at least one frame")
    return path, doc


def _fps(doc: dict[str, Any], path: Path, fps: float | None) -> tuple[float, str]:
    """The frame rate and where it came from (module docstring)."""
    if fps is not None:
        if not (math.isfinite(fps) and fps > 0):
            raise InputError(f"--fps: expected a positive frame rate in Hz, got {fps}")
        return float(fps), "--fps"
    scene = doc.get("scene")
    if isinstance(scene, str) and scene:
        truth = Path(scene) / "truth.json"
        if not truth.is_file() and not Path(scene).is_absolute():
            truth = path.parent / scene / "truth.json"
        if truth.is_file():
            try:
                value = float(json.loads(truth.read_text(encoding="utf-8"))["fps"])
                if math.isfinite(value) and value > 0:
                    return value, str(truth)
            except (ValueError, KeyError, TypeError, OSError):
                pass
            log.warning("%s: no usable fps; using %g fps (pass --fps)", truth, DEFAULT_FPS)
    return DEFAULT_FPS, "default"


def _array(value: Any, key: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    """A frame's field as float64 of ``shape`` (null → NaN)."""
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {key}: expected numbers (or null), got {value!r}") from None
    if a.shape != shape:
        raise InputError(f"{where}: {key}: expected shape {shape}, got {a.shape}")
    return a


#: poses.json's per-frame fields the exports read, with their shapes.
_FIELDS = {
    "thorax_rotvec_rad": (3,),
    "thorax_translation_mm": (3,),
    "shoulder_quaternion_wxyz": (2, 4),
    "elbow_flexion_deg": (2,),
    "pronation_deg": (2,),
}


def _frames(doc: dict[str, Any], path: Path) -> tuple[np.ndarray, list[str], dict[str, np.ndarray]]:
    """Frame numbers ``(F,)``, statuses and the fields of :data:`_FIELDS` plus ``joints_mm``
    ``(F, 6, 3)`` (JOINT_NAMES order), stacked over the frames."""
    from armtrack.tracker.fitting.upper_kinematics import JOINT_NAMES

    frames, status = [], []
    cols: dict[str, list[np.ndarray]] = {k: [] for k in (*_FIELDS, "joints_mm")}
    for i, rec in enumerate(doc["frames"]):
        where = f"{path}: frames[{i}]"
        if not isinstance(rec, dict) or not isinstance(rec.get("frame"), int):
            raise InputError(f"{where}: expected a record with an integer 'frame'")
        frames.append(rec["frame"])
        status.append(str(rec.get("status", "ok")))
        missing = [k for k in (*_FIELDS, "joints_mm") if k not in rec]
        if missing:
            raise InputError(f"{where}: no {', '.join(missing)}; not a complete poses.json")
        for key, shape in _FIELDS.items():
            cols[key].append(_array(rec[key], key, shape, where))
        joints = rec["joints_mm"]
        if not isinstance(joints, dict) or set(joints) != set(JOINT_NAMES):
            raise InputError(f"{where}: joints_mm: expected the joints {', '.join(JOINT_NAMES)}")
        cols["joints_mm"].append(
            _array([joints[k] for k in JOINT_NAMES], "joints_mm", (6, 3), where)
        )
    f = np.asarray(frames, dtype=np.int64)
    if np.any(np.diff(f) <= 0):
        k = int(np.argmax(np.diff(f) <= 0)) + 1
        raise InputError(
            f"{path}: frames[{k}]: frame {f[k]} after {f[k - 1]}; expected increasing frames"
        )
    return f, status, {k: np.stack(v) for k, v in cols.items()}


def read_upper_poses(path: str | Path, *, fps: float | None = None, up: str = "z") -> UpperPoses:
    """Read an upper-body poses.json (module docstring) for the writers.

    Args:
        path: the ``poses.json`` (or the tracking output folder holding it).
        fps: frames per second; default the scene's ``truth.json`` ``fps``, else 30.
        up: ``"z"`` (the scene's world) or ``"y"`` (turned so that Y is up).

    Raises:
        InputError: a missing or unreadable file, a single-arm or other poses file, another
            version, bad sizes or fields, frames not increasing, no frame with a pose, joints
            that disagree with the pose parameters (an edited file).
    """
    import torch

    from armtrack.config import ConfigError, load_config
    from armtrack.tracker.fitting.upper_body import UpperBodySizes
    from armtrack.tracker.fitting.upper_kinematics import UpperBodyParams, forward_upper_body

    if up not in UP_AXES:
        raise InputError(f"--up: expected z or y, got {up!r}")
    path, doc = _load(Path(path))
    rate, rate_source = _fps(doc, path, fps)
    try:
        sizes = load_config(UpperBodySizes, doc.get("sizes") or {})
    except ConfigError as err:
        raise InputError(f"{path}: sizes: {err}") from None
    frames, status, c = _frames(doc, path)
    n = len(frames)
    rv, t, q, el, pr, joints_mm = (c[k] for k in (*_FIELDS, "joints_mm"))
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    finite = np.isfinite(np.concatenate([v.reshape(n, -1) for v in c.values()], 1)).all(1)
    bad = finite & np.any(norm[..., 0] < 1e-6, axis=-1)
    if bad.any():
        raise InputError(
            f"{path}: frame {frames[bad][0]}: a zero shoulder quaternion; the file is damaged: "
            "export the tracker's own poses.json"
        )
    has = finite & np.array([s != "no_data" for s in status])
    if not has.any():
        raise InputError(
            f"{path}: no frame has a pose (all {n} are no_data or null); nothing to export"
        )
    with np.errstate(invalid="ignore", divide="ignore"):  # rows without a pose: NaN
        q = q / norm
    T = torch.from_numpy
    with torch.no_grad():
        pose = forward_upper_body(
            UpperBodyParams(
                T(rv[has]), T(t[has]), T(q[has]), T(np.deg2rad(el[has])), T(np.deg2rad(pr[has]))
            ),
            sizes,
        )
    err = np.abs(pose.joints_mm.numpy() - joints_mm[has]).max(axis=(1, 2))
    if err.max() > 1e-2:
        k = int(np.argmax(err))
        raise InputError(
            f"{path}: frame {frames[has][k]}: joints_mm differ by {err[k]:.3g} mm from the pose "
            "parameters posed with the file's sizes; the file was edited or mixed from two runs: "
            "export the tracker's own poses.json"
        )
    A = UP_AXES[up]

    def full(x: torch.Tensor, rotations: bool = False) -> np.ndarray:
        """Rows of the posed frames → all ``F`` rows (NaN where no pose), turned to ``up``."""
        out = np.full((n, *x.shape[1:]), np.nan)
        out[has] = A @ x.numpy() if rotations else x.numpy() @ A.T
        return out

    hand_tip = pose.wrist_mm + sizes.hand_length_mm * pose.R_world_hand[..., :, 0]
    nan_if = np.where(has, 1.0, np.nan)
    return UpperPoses(
        source=path,
        frames=frames,
        status=tuple(status),
        has_pose=has,
        fps=rate,
        fps_source=rate_source,
        sizes=sizes,
        up=up,
        R_world_thorax=full(pose.R_world_thorax, True),
        thorax_mm=full(pose.T_world_thorax[..., :3, 3]),
        shoulder_q=q * nan_if[:, None, None],
        elbow_deg=el * nan_if[:, None],
        pronation_deg=pr * nan_if[:, None],
        joints_mm=joints_mm @ A.T * nan_if[:, None, None],
        hand_tip_mm=full(hand_tip),
        R_world_upper=full(pose.R_world_upper, True),
        R_world_fore=full(pose.R_world_fore, True),
        R_world_hand=full(pose.R_world_hand, True),
    )
