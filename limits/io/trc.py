"""TRC marker files (the OpenSim / Motion Analysis text format).

The standard layout is tab-separated::

    PathFileType  4  (X/Y/Z)  trial.trc
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
    60        60          100        21          m      60            1                   100
    Frame#  Time  Neck        RShoulder   …
                  X1  Y1  Z1  X2  Y2  Z2  …
    1       0.0   …

followed by one row per frame: frame number, time, then x, y, z per marker; empty cells (or a
row cut short) are missing. The comma-separated variant some tools write (for example pyomeca's
``markers.trc``, padded with empty cells) is read the same way. ``Units`` is converted to
millimetres; ``NumFrames`` / ``NumMarkers`` that disagree with the data are logged and the data
wins. Axes are the file's own (OpenSim: Y up).
"""

from __future__ import annotations

import csv
import logging
import math
from pathlib import Path

import numpy as np

from armtrack.limits.io.common import LabelledPoints, MarkerFileError, unit_scale_to_mm

__all__ = ["read_trc_points"]

log = logging.getLogger(__name__)


def _delimiter(first_line: str, path: Path) -> str:
    if "\t" in first_line:
        return "\t"
    if "," in first_line:
        return ","
    raise MarkerFileError(
        f"{path}, line 1: expected a tab- (or comma-) separated TRC header starting with "
        f"'PathFileType', got {first_line[:60]!r}; whitespace-aligned TRC files are not supported, "
        f"re-export with tabs"
    )


def read_trc_points(path: str | Path, *, units: str | None = None) -> LabelledPoints:
    """Read every marker of a TRC file.

    Args:
        path: the ``.trc`` file.
        units: override the header's ``Units`` (for files that state it wrongly).

    Returns:
        :class:`armtrack.limits.io.markerset.LabelledPoints`, ``points`` ``(frames, markers, 3)`` in mm.

    Raises:
        MarkerFileError: the header lines are not those of a TRC file, a cell is not a finite number,
            or a row has more values than there are markers; the message names the line.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "t.trc"
        >>> _ = p.write_text("PathFileType\\t4\\t(X/Y/Z)\\tt.trc\\n"
        ...     "DataRate\\tCameraRate\\tNumFrames\\tNumMarkers\\tUnits\\n50\\t50\\t1\\t1\\tm\\n"
        ...     "Frame#\\tTime\\tRELB\\t\\t\\n\\t\\tX1\\tY1\\tZ1\\n1\\t0\\t0.1\\t0.2\\t\\n")
        >>> r = read_trc_points(p)
        >>> r.labels, r.points.tolist(), r.rate_hz
        (['RELB'], [[[100.0, 200.0, nan]]], 50.0)
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig", errors="replace")
    except FileNotFoundError:
        raise MarkerFileError(f"{path}: file not found; check the path") from None
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise MarkerFileError(
            f"{path}: the file is empty (or starts with a blank line); expected a TRC header"
        )
    delim = _delimiter(lines[0], path)
    rows = list(csv.reader(lines, delimiter=delim))
    if rows[0][0].strip().lower() != "pathfiletype":
        raise MarkerFileError(
            f"{path}, line 1: expected a TRC file starting with 'PathFileType', got {rows[0][0][:40]!r}"
        )
    if len(rows) < 5:
        raise MarkerFileError(
            f"{path}: expected 5 header lines (PathFileType, keys, values, marker labels, X1/Y1/Z1), "
            f"got {len(rows)} lines"
        )
    keys = [k.strip() for k in rows[1]]
    vals = [v.strip() for v in rows[2]]
    info = {k.lower(): v for k, v in zip(keys, vals, strict=False) if k}
    if "units" not in info and units is None:
        raise MarkerFileError(
            f"{path}, line 2: no 'Units' in the TRC header (keys: {', '.join(k for k in keys if k)}); "
            f"pass units= (e.g. 'mm' or 'm')"
        )
    unit = units or info["units"]
    scale = unit_scale_to_mm(unit, f"{path}: --units" if units else f"{path}, line 3 (Units)")
    rate_hz: float | None = None
    for key in ("datarate", "camerarate"):
        try:
            rate_hz = float(info[key])
            if math.isfinite(rate_hz) and rate_hz > 0:
                break
            rate_hz = None
        except (KeyError, ValueError):
            continue
    label_row = rows[3]
    if not label_row or label_row[0].strip().lower() not in ("frame#", "frame"):
        raise MarkerFileError(
            f"{path}, line 4: expected the marker label row 'Frame#, Time, <label>, , , …', "
            f"got {delim.join(label_row)[:60]!r}"
        )
    labels = [c.strip() for c in label_row[2:] if c.strip()]
    if not labels:
        raise MarkerFileError(f"{path}, line 4: no marker labels after Frame# and Time")
    n_m = len(labels)
    try:
        declared = int(float(info.get("nummarkers", n_m)))
    except (ValueError, OverflowError):
        declared = n_m
    if declared != n_m:
        log.warning(
            "%s: NumMarkers says %d but line 4 has %d labels; using the labels", path, declared, n_m
        )
    frames: list[int] = []
    data: list[np.ndarray] = []
    for ln, row in enumerate(rows[5:], start=6):
        if not any(c.strip() for c in row):
            continue
        cells = [c.strip() for c in row]
        extra = [c for c in cells[2 + 3 * n_m :] if c]
        if extra:
            raise MarkerFileError(
                f"{path}, line {ln}: {len(cells)} cells but {n_m} markers need at most {2 + 3 * n_m} "
                f"(frame, time, x/y/z each); check the marker label row (line 4)"
            )
        try:
            fv = float(cells[0])
            if not math.isfinite(fv) or abs(fv) > 2**62:
                raise ValueError
        except ValueError:
            raise MarkerFileError(
                f"{path}, line {ln}, column 1: expected a frame number, got {cells[0]!r}"
            ) from None
        vec = np.full(3 * n_m, np.nan)
        for c, cell in enumerate(cells[2 : 2 + 3 * n_m]):
            if cell:
                try:
                    vec[c] = float(cell)
                    if math.isinf(vec[c]):
                        raise ValueError
                except ValueError:
                    raise MarkerFileError(
                        f"{path}, line {ln}, column {c + 3} ({labels[c // 3]} {'XYZ'[c % 3]}): "
                        f"expected a number or an empty cell, got {cell!r}"
                    ) from None
        frames.append(round(fv))
        data.append(vec)
    n = len(frames)
    try:
        declared_frames = int(float(info.get("numframes", n)))
    except (ValueError, OverflowError):
        declared_frames = n
    if declared_frames != n:
        log.warning(
            "%s: NumFrames says %d but the file has %d data rows; using the rows",
            path,
            declared_frames,
            n,
        )
    with np.errstate(over="ignore"):  # an overflow is refused just below
        pts = (np.stack(data) if data else np.zeros((0, 3 * n_m))).reshape(n, n_m, 3) * scale
    if np.isinf(pts).any():
        raise MarkerFileError(
            f"{path}: values too large for numbers once converted from {unit} to mm; check the "
            f"cells and the unit (Units, or --units)"
        )
    return LabelledPoints(
        labels=labels,
        points=pts,
        frame_numbers=np.asarray(frames, dtype=np.int64),
        rate_hz=rate_hz,
        source=str(path),
        source_units=unit,
    )
