"""Read any supported marker file under our marker names: :func:`read_markers`.

The one place that knows every format: the suffix picks the reader (:mod:`.csv_markers`,
:mod:`.c3d`, :mod:`.trc`, :mod:`.bvh`), whose labelled points a marker set
(:mod:`.markerset`) then names. The readers never import this module.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import numpy as np

from armtrack.limits.io.bvh import read_bvh_markers
from armtrack.limits.io.c3d import read_c3d_points
from armtrack.limits.io.common import (
    LabelledPoints,
    MarkerData,
    MarkerFileError,
    warn_if_not_human_sized,
)
from armtrack.limits.io.csv_markers import read_markers_csv
from armtrack.limits.io.markerset import apply_markerset, load_markerset
from armtrack.limits.io.trc import read_trc_points

__all__ = ["CSV_UNITS", "SUPPORTED_SUFFIXES", "read_markers"]

log = logging.getLogger(__name__)

#: File types :func:`read_markers` reads.
SUPPORTED_SUFFIXES = (".csv", ".c3d", ".trc", ".bvh")

#: The length units a marker CSV may be written in (mm per unit).
CSV_UNITS = {"mm": 1.0, "m": 1000.0}

_SIDES = ("right", "left")


def read_markers(
    path: str | Path,
    *,
    markerset: str | Path | Mapping[str, object] | None = None,
    units: str | None = None,
    joint: str | None = None,
    side: Literal["right", "left"] = "right",
) -> MarkerData:
    """Read markers from a ``.csv``, ``.c3d``, ``.trc`` or ``.bvh`` file, under our names.

    Args:
        path: the file; its suffix picks the reader.
        markerset: how the file's labels map to our names (see :mod:`armtrack.limits.io.markerset`);
            ``None``: CSV keeps its names, other formats must already use our names.
        units: the file's length unit where the file does not say or says wrongly: CSV
            (default ``"mm"``), BVH (default ``"m"``, see :func:`armtrack.limits.io.bvh.read_bvh_points`);
            for C3D and TRC it overrides the unit in the header. A CSV whose upper arm is not
            human-sized in that unit is read, with a warning naming the ``--units`` to pass.
        joint: BVH only: the shoulder joint (default ``RightShoulder`` / ``LeftShoulder``).
        side: which side's section of the marker set (and BVH default joint) to use. Left arms
            are not mirrored here: pass the same ``side`` to :func:`armtrack.limits.frames_from_markers`.

    Returns:
        :class:`MarkerData` in millimetres.

    Raises:
        MarkerFileError: unknown suffix or unit, unreadable file, or labels the marker set needs
            are absent.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MarkerFileError(
            f"{path}: unsupported file type {path.suffix or '(no suffix)'!r}; supported: "
            f"{', '.join(SUPPORTED_SUFFIXES)}"
        )
    if not path.is_file():
        raise MarkerFileError(f"{path}: file not found; check the path")
    if side not in _SIDES:
        raise MarkerFileError(f"side: expected 'right' or 'left', got {side!r}")
    if joint is not None and suffix != ".bvh":
        raise MarkerFileError(
            f"joint: only used for .bvh files, got joint={joint!r} for {path.name}"
        )
    mset = None if markerset is None else load_markerset(markerset, side=side)
    if suffix == ".csv":
        return _read_csv(path, mset, units)
    if suffix == ".c3d":
        return apply_markerset(read_c3d_points(path, units=units), mset)
    if suffix == ".trc":
        return apply_markerset(read_trc_points(path, units=units), mset)
    return read_bvh_markers(path, markerset=mset, units=units or "m", joint=joint, side=side)


def _read_csv(path: Path, mset: object, units: str | None) -> MarkerData:
    if units not in (None, *CSV_UNITS):
        raise MarkerFileError(
            f"{path}: --units {units!r}: a marker CSV is in 'mm' or 'm'; pass --units mm or "
            f"--units m"
        )
    data = read_markers_csv(path, units=units or "mm")  # type: ignore[arg-type]
    if mset is not None:
        names = list(data.markers)
        raw = LabelledPoints(
            names,
            np.stack([data.markers[k] for k in names], axis=1)
            if names
            else np.zeros((data.n_frames, 0, 3)),
            data.frame_numbers,
            None,
            str(path),
            data.source_units,
        )
        data = apply_markerset(raw, mset)  # type: ignore[arg-type]
    unit = units or "mm"
    warn_if_not_human_sized(
        data.markers,
        source=str(path),
        units=unit,
        scale=CSV_UNITS[unit],
        choices=CSV_UNITS,
        logger=log,
    )
    return data
