"""C3D export of an upper-body sequence (Vicon Nexus, Mokka, OpenSim, ezc3d): the TRC markers.

The points are the virtual markers of the TRC export, with the same names and order
(:data:`armtrack.tracker.exports.trc.TRC_MARKERS`, from
:func:`armtrack.tracker.exports.trc.trc_markers`), written with ezc3d:

* ``POINT:LABELS`` the marker names, ``POINT:UNITS`` ``"mm"`` (or ``"m"``), ``POINT:RATE`` the
  poses' frame rate (:func:`armtrack.tracker.exports.upper.read_upper_poses`), float32 samples;
* one frame per frame number from the first to the last, the header's first frame being the
  scene's first frame (time ``frame / fps`` s), so a C3D and a TRC of the same poses line up;
* a frame without a pose (and a frame number poses.json skips) holds missing points the way C3D
  marks them: residual −1, coordinates 0; points with a pose have residual 0 (computed, not
  seen by cameras) and no camera bits.

Positions are in the world axes of the poses (Z up unless exported with ``up="y"``), as the TRC
export. :func:`armtrack.limits.io.c3d.read_c3d_points` reads the file back.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from armtrack.tracker.exports.trc import TRC_MARKERS, trc_markers
from armtrack.tracker.exports.upper import UpperPoses, length_scale

__all__ = ["C3D_MISSING_RESIDUAL", "c3d_points", "write_c3d"]

#: The residual C3D gives a point that was not reconstructed (its coordinates are then 0).
C3D_MISSING_RESIDUAL = -1.0


def c3d_points(poses: UpperPoses, units: str = "mm") -> tuple[np.ndarray, np.ndarray, int]:
    """The markers of :data:`TRC_MARKERS` per frame number, laid out as ezc3d writes them.

    Args:
        poses: from :func:`armtrack.tracker.exports.upper.read_upper_poses`.
        units: ``"mm"`` or ``"m"``.

    Returns:
        ``(points, residuals, first)``: ``points`` ``(4, 9, N)`` (x, y, z in ``units``, then 1;
        0 where missing), ``residuals`` ``(1, 9, N)`` (0, or :data:`C3D_MISSING_RESIDUAL` where
        missing), for the ``N`` frame numbers from ``first`` to the last frame.
    """
    scale, _ = length_scale(units)
    first = int(poses.frames[0])
    n = int(poses.frames[-1]) - first + 1
    xyz = np.full((n, len(TRC_MARKERS), 3), np.nan)
    xyz[poses.frames - first] = trc_markers(poses) * scale
    missing = ~np.isfinite(xyz).all(axis=-1)  # (N, 9)
    xyz[missing] = 0.0
    points = np.ones((4, len(TRC_MARKERS), n))
    points[:3] = np.transpose(xyz, (2, 1, 0))
    residuals = np.where(missing.T, C3D_MISSING_RESIDUAL, 0.0)[None]
    return points, residuals, first


def write_c3d(poses: UpperPoses, path: str | Path, *, units: str = "mm") -> Path:
    """Write ``poses`` as a C3D marker file (module docstring), atomically.

    ezc3d writes only to a named ``.c3d`` path, so the file is built in a scratch folder and its
    bytes go through :func:`armtrack.fileio.atomic_write`: a failed export leaves no file, or
    the older one, at ``path``.

    Args:
        poses: from :func:`armtrack.tracker.exports.upper.read_upper_poses`.
        path: the ``.c3d`` to write (its folder is created).
        units: ``"mm"`` or ``"m"``.

    Returns:
        ``path``.
    """
    import ezc3d

    from armtrack.fileio import atomic_write

    path = Path(path)
    points, residuals, first = c3d_points(poses, units)
    c = ezc3d.c3d()
    point = c["parameters"]["POINT"]
    point["LABELS"]["value"] = list(TRC_MARKERS)
    point["UNITS"]["value"] = [units]
    point["RATE"]["value"] = [float(poses.fps)]
    c["header"]["points"]["first_frame"] = first
    c["data"]["points"] = points
    c["data"]["meta_points"] = {"residuals": residuals}
    with atomic_write(path, "wb") as f, tempfile.TemporaryDirectory(prefix="armtrack-c3d-") as tmp:
        scratch = Path(tmp) / "points.c3d"
        c.write(str(scratch))
        f.write(scratch.read_bytes())
    return path
