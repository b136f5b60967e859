"""TRC export of an upper-body sequence (OpenSim, Mokka): virtual markers at the fitted joints.

Markers (:data:`TRC_MARKERS`): ``IJ`` (the thorax origin), then per side (right, left) the
shoulder, elbow and wrist centres of poses.json's ``joints_mm`` and a hand tip (the wrist plus
the fitted hand length along the hand's x). The layout is OpenSim's (tab-separated)::

    PathFileType  4  (X/Y/Z)  poses.trc
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
    30        30          40         9           mm     30            0                   40
    Frame#  Time  IJ        right_shoulder  …
                  X1 Y1 Z1  X2 Y2 Z2        …

then one row per frame number from the first to the last (``Frame#`` is the scene's frame, time
``frame / fps`` s); a frame without a pose has empty cells. Positions are in the world axes of
the poses (Z up unless exported with ``up="y"``, OpenSim's axes), mm or m as ``Units`` says.
:func:`armtrack.limits.io.trc.read_trc_points` reads the file back.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from armtrack.tracker.exports.upper import UpperPoses, format_value, length_scale

__all__ = ["TRC_MARKERS", "trc_markers", "write_trc"]

#: The virtual markers, in file order.
TRC_MARKERS = (
    "IJ",
    "right_shoulder",
    "right_elbow",
    "right_wrist",
    "right_hand_tip",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
    "left_hand_tip",
)


def trc_markers(poses: UpperPoses) -> np.ndarray:
    """The markers of :data:`TRC_MARKERS` per row of ``poses``: ``(F, 9, 3)`` mm, NaN without a
    pose."""
    j = poses.joints_mm.reshape(-1, 2, 3, 3)  # (F, side, shoulder/elbow/wrist, 3)
    arms = np.concatenate((j, poses.hand_tip_mm[:, :, None, :]), axis=2).reshape(-1, 8, 3)
    return np.concatenate((poses.thorax_mm[:, None, :], arms), axis=1)


def write_trc(poses: UpperPoses, path: str | Path, *, units: str = "mm") -> Path:
    """Write ``poses`` as a TRC marker file (module docstring), atomically.

    Args:
        poses: from :func:`armtrack.tracker.exports.upper.read_upper_poses`.
        path: the ``.trc`` to write (its folder is created).
        units: ``"mm"`` or ``"m"``.

    Returns:
        ``path``.
    """
    from armtrack.fileio import atomic_write

    scale, dec = length_scale(units)
    path = Path(path)
    first, last = int(poses.frames[0]), int(poses.frames[-1])
    n = last - first + 1
    pts = np.full((n, len(TRC_MARKERS), 3), np.nan)
    pts[poses.frames - first] = trc_markers(poses) * scale
    rate = f"{poses.fps:g}"
    m = len(TRC_MARKERS)
    header = [
        ["PathFileType", "4", "(X/Y/Z)", path.name],
        [
            "DataRate",
            "CameraRate",
            "NumFrames",
            "NumMarkers",
            "Units",
            "OrigDataRate",
            "OrigDataStartFrame",
            "OrigNumFrames",
        ],
        [rate, rate, str(n), str(m), units, rate, str(first), str(n)],
        ["Frame#", "Time", *(c for name in TRC_MARKERS for c in (name, "", ""))],
        ["", "", *(f"{a}{i}" for i in range(1, m + 1) for a in "XYZ")],
        [],
    ]
    with atomic_write(path, newline="") as f:
        for row in header:
            f.write("\t".join(row) + "\n")
        for k in range(n):
            cells = [str(first + k), format_value((first + k) / poses.fps, 6)]
            cells += [format_value(float(v), dec) for v in pts[k].reshape(-1)]
            f.write("\t".join(cells) + "\n")
    return path
