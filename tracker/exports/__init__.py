"""Exports of a tracked upper-body sequence to the tools researchers use.

:func:`export_poses` reads the ``poses.json`` of ``armtrack track --body upper``
(:func:`armtrack.tracker.exports.upper.read_upper_poses`) and writes one of:

* ``bvh`` — a skeleton with the fitted sizes for Blender / MotionBuilder
  (:mod:`armtrack.tracker.exports.bvh`);
* ``trc`` — virtual markers at the joints for OpenSim / Mokka (:mod:`armtrack.tracker.exports.trc`);
* ``c3d`` — the same markers as a C3D file, through ezc3d, for Vicon Nexus / Mokka / OpenSim
  (:mod:`armtrack.tracker.exports.c3d`);
* ``mot`` — OpenSim joint angles with ISB names (:mod:`armtrack.tracker.exports.mot`).

Every file is written atomically (:func:`armtrack.fileio.atomic_write`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from armtrack.errors import InputError
from armtrack.tracker.exports.bvh import write_bvh
from armtrack.tracker.exports.c3d import write_c3d
from armtrack.tracker.exports.mot import MotTable, isb_shoulder_angles, read_mot, write_mot
from armtrack.tracker.exports.trc import TRC_MARKERS, write_trc
from armtrack.tracker.exports.upper import UpperPoses, length_scale, read_upper_poses

__all__ = [
    "DEFAULT_UNITS",
    "EXPORT_FORMATS",
    "TRC_MARKERS",
    "ExportResult",
    "MotTable",
    "UpperPoses",
    "export_output_path",
    "export_poses",
    "isb_shoulder_angles",
    "read_mot",
    "read_upper_poses",
    "write_bvh",
    "write_c3d",
    "write_mot",
    "write_trc",
]

#: The formats :func:`export_poses` writes, with their writers.
EXPORT_FORMATS = {"bvh": write_bvh, "trc": write_trc, "c3d": write_c3d, "mot": write_mot}
#: Each format's default length unit: the project's mm, OpenSim's metres for joint coordinates.
DEFAULT_UNITS = {"bvh": "mm", "trc": "mm", "c3d": "mm", "mot": "m"}


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_poses` wrote: the file, its format and unit, the frames of poses.json,
    those without a pose, and the frame rate with where it came from."""

    path: Path
    format: str
    units: str
    frames: int
    missing: int
    fps: float
    fps_source: str


def _check_format(to: str) -> str:
    fmt = str(to).strip().lower().lstrip(".")
    if fmt not in EXPORT_FORMATS:
        raise InputError(f"--to: expected one of {', '.join(EXPORT_FORMATS)}, got {to!r}")
    return fmt


def export_output_path(poses_path: str | Path, to: str, out: str | Path | None = None) -> Path:
    """Where :func:`export_poses` writes: ``out`` when it names a ``.<to>`` file; ``out/poses.<to>``
    when it is a folder (existing, or a name without extension); by default ``poses.<to>`` beside
    the poses file.

    Raises:
        InputError: an unknown format, or ``out`` with another extension.
    """
    fmt = _check_format(to)
    src = Path(poses_path)
    if out is None:
        return (src if src.is_dir() else src.parent) / f"poses.{fmt}"
    out = Path(out)
    if out.is_dir() or not out.suffix:
        return out / f"poses.{fmt}"
    if out.suffix.lower() != f".{fmt}":
        raise InputError(
            f"-o {out}: the extension {out.suffix} does not match --to {fmt}; name it "
            f"{out.with_suffix('.' + fmt).name} or give a folder"
        )
    return out


def export_poses(
    poses_path: str | Path,
    to: str,
    out: str | Path | None = None,
    *,
    fps: float | None = None,
    up: str = "z",
    units: str | None = None,
) -> ExportResult:
    """Export an upper-body ``poses.json`` as BVH, TRC, C3D or MOT (module docstring).

    Args:
        poses_path: the ``poses.json`` (or the tracking output folder holding it).
        to: ``"bvh"``, ``"trc"``, ``"c3d"`` or ``"mot"`` (:data:`EXPORT_FORMATS`).
        out: the file or folder to write (:func:`export_output_path`; folders are created).
        fps: frames per second; default the scene's ``truth.json`` ``fps``, else 30.
        up: ``"z"`` keeps the scene's world axes; ``"y"`` turns them so that Y is up.
        units: ``"mm"`` or ``"m"``; default :data:`DEFAULT_UNITS` of the format.

    Raises:
        InputError: an unknown format, axis or unit; a poses file that is not upper-body
            poses (:func:`armtrack.tracker.exports.upper.read_upper_poses`).
    """
    fmt = _check_format(to)
    target = export_output_path(poses_path, fmt, out)
    unit = units or DEFAULT_UNITS[fmt]
    length_scale(unit)  # a bad unit fails before the poses are read
    poses = read_upper_poses(poses_path, fps=fps, up=up)
    EXPORT_FORMATS[fmt](poses, target, units=unit)
    return ExportResult(
        path=target,
        format=fmt,
        units=unit,
        frames=len(poses.frames),
        missing=poses.n_missing,
        fps=poses.fps,
        fps_source=poses.fps_source,
    )
