"""Motion-capture file readers and marker-set mapping (the file edge of ``limits``).

Every reader returns :class:`MarkerData`: our marker names (``shoulder``, ``elbow``, ``wrist``;
optionally ``neck``, ``IJ``, ``PX``, ``C7``, ``T8``) → ``(frames, 3)`` float64 positions in
millimetres, NaN = missing, ready for :func:`armtrack.limits.frames_from_markers`.

* :func:`read_markers` — any supported file (``.csv``, ``.c3d``, ``.trc``, ``.bvh``), with a
  marker set (:mod:`armtrack.limits.io.markerset`) mapping the file's labels to our names;
  :mod:`armtrack.limits.io.read` holds it, the only module that imports every reader;
* :func:`read_markers_csv` / :func:`write_markers_csv` — our marker CSV contract;
* :func:`read_poses` / :func:`write_rows_csv` — pose tables for checking a model, result tables.

Shared types (:class:`MarkerData`, :class:`LabelledPoints`, :class:`MarkerFileError`, units) live
in :mod:`armtrack.limits.io.common`; modules import downwards only (common ← readers and marker
sets ← ``read`` ← ``poses``), so the package has no import cycle.
"""

from armtrack.limits.io.bvh import (
    BvhSkeleton,
    bvh_forward_kinematics,
    parse_bvh,
    read_bvh_markers,
    read_bvh_points,
)
from armtrack.limits.io.c3d import read_c3d_points
from armtrack.limits.io.common import OUR_MARKERS, LabelledPoints, MarkerData, MarkerFileError
from armtrack.limits.io.csv_markers import read_markers_csv, write_markers_csv
from armtrack.limits.io.markerset import (
    BUILTIN_MARKERSETS,
    MarkerSet,
    apply_markerset,
    load_markerset,
)
from armtrack.limits.io.poses import QUATERNION_HEADER, Poses, read_poses, write_rows_csv
from armtrack.limits.io.read import read_markers
from armtrack.limits.io.trc import read_trc_points

__all__ = [
    "BUILTIN_MARKERSETS",
    "OUR_MARKERS",
    "QUATERNION_HEADER",
    "BvhSkeleton",
    "LabelledPoints",
    "MarkerData",
    "MarkerFileError",
    "MarkerSet",
    "Poses",
    "apply_markerset",
    "bvh_forward_kinematics",
    "load_markerset",
    "parse_bvh",
    "read_bvh_markers",
    "read_bvh_points",
    "read_c3d_points",
    "read_markers",
    "read_markers_csv",
    "read_poses",
    "read_trc_points",
    "write_markers_csv",
    "write_rows_csv",
]
