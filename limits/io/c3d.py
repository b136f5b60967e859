"""C3D marker files, read with ezc3d.

Uses ``POINT:LABELS`` (continued by ``LABELS2``, ``LABELS3`` … past 255 points), ``POINT:UNITS``
(converted to millimetres), ``POINT:RATE`` and the header's first frame. A file holding fewer
frames than its header declares (truncated) is read with a warning naming both counts. Points that the file
marks invalid (a negative residual) or that ezc3d gives as NaN are missing. Analog channels are
ignored. Axes are the recording's own (usually Z up).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from armtrack.limits.io.common import LabelledPoints, MarkerFileError, unit_scale_to_mm

__all__ = ["read_c3d_points"]

log = logging.getLogger(__name__)


def _param(group: dict, name: str) -> object | None:
    entry = group.get(name)
    if not isinstance(entry, dict):
        return None
    value = entry.get("value")
    if value is None or (hasattr(value, "__len__") and len(value) == 0):
        return None
    return value


def _header_frames(path: Path) -> int | None:
    """Frames the C3D header declares (last − first + 1), read from the raw bytes.

    ezc3d shortens its header copy to the frames it could read, so a truncated file looks
    whole there. ``None`` when the header cannot tell (unreadable, or a count past the 16-bit
    header field, stored in ``POINT:FRAMES`` instead).
    """
    try:
        with open(path, "rb") as f:
            head = f.read(512)
            param_block = head[0] if head else 0
            f.seek(max(param_block - 1, 0) * 512)
            param_head = f.read(4)
    except OSError:
        return None
    if len(head) < 10 or len(param_head) < 4:
        return None
    order = "big" if param_head[3] == 86 else "little"  # 84 Intel, 85 DEC, 86 MIPS
    first = int.from_bytes(head[6:8], order)
    last = int.from_bytes(head[8:10], order)
    if last >= 0xFFFF or last < first:
        return None
    return last - first + 1


def _parameter_problem(path: Path) -> str | None:
    """What makes the parameter section unreadable, or ``None`` (also when it cannot tell).

    ezc3d allocates whatever a record claims before reading it: a description length byte over
    127 (read as a negative count) or a parameter larger than the section makes it allocate
    gigabytes and take tens of seconds before it fails. Walk the records (C3D spec: name length,
    group id, name, offset to the next record, then type, dimensions and data for a parameter,
    then the description) and refuse those first.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(512)
            base = max(head[0] - 1, 0) * 512 if head else 0
            f.seek(base)
            section = f.read(4)
            if len(head) < 512 or len(section) < 4:
                return None
            # the blocks the section declares, or up to the data's first block if more (lenient)
            order = "big" if section[3] == 86 else "little"
            data_start = int.from_bytes(head[16:18], order)
            f.seek(base)
            section = f.read(max(section[2], data_start - head[0], 1) * 512)
    except OSError:
        return None
    pos = 4
    while pos + 2 <= len(section):
        n_name = abs(int.from_bytes(section[pos : pos + 1], "little", signed=True))
        if n_name == 0:
            return None
        group = int.from_bytes(section[pos + 1 : pos + 2], "little", signed=True) < 0
        at = pos + 2 + n_name  # the offset to the next record
        desc = at + 2
        if not group:
            n_dims = section[at + 3] if at + 3 < len(section) else 0
            dims = section[at + 4 : at + 4 + n_dims]
            # bytes per value (-1: characters)
            kind = int.from_bytes(section[at + 2 : at + 3], "little", signed=True)
            size = math.prod(dims) * abs(kind)
            desc = at + 4 + n_dims + size
        if desc >= len(section):
            return f"the parameter record at byte {base + pos} runs past the parameter section"
        if section[desc] > 127:
            return (
                f"the parameter record at byte {base + pos} has a description length of "
                f"{section[desc]}"
            )
        step = int.from_bytes(section[at : at + 2], order, signed=True)
        if step <= 0:
            return None
        pos = at + step
    return None


def read_c3d_points(path: str | Path, *, units: str | None = None) -> LabelledPoints:
    """Read every 3-D point of a C3D file.

    Args:
        path: the ``.c3d`` file.
        units: override ``POINT:UNITS`` (for files that state it wrongly; the ``--units``
            option); default: the file's.

    Returns:
        :class:`armtrack.limits.io.markerset.LabelledPoints` with ``points`` ``(frames, points, 3)`` in mm,
        frame numbers counted from the header's first frame; ``rate_hz`` ``None`` when
        ``POINT:RATE`` is missing or not a positive number.

    Raises:
        MarkerFileError: the file cannot be parsed, has no points or infinite ones, or an unknown
            unit.
    """
    path = Path(path)
    try:
        import ezc3d
    except ImportError:  # pragma: no cover - ezc3d is a declared dependency
        raise MarkerFileError(
            f"{path}: reading C3D needs the ezc3d package (pip install ezc3d)"
        ) from None
    problem = _parameter_problem(path)
    if problem is not None:
        raise MarkerFileError(f"{path}: not a readable C3D file ({problem}; a corrupt file?)")
    try:
        c = ezc3d.c3d(str(path))
    except Exception as err:  # ezc3d raises plain RuntimeError / IOError on bad files
        raise MarkerFileError(f"{path}: not a readable C3D file ({err})") from None
    group = c["parameters"].get("POINT", {})
    labels: list[str] = []
    for key in ["LABELS"] + [f"LABELS{i}" for i in range(2, 100)]:
        value = _param(group, key)
        if value is None:
            if key != "LABELS":
                break
            continue
        labels += [str(v).strip() for v in value]
    pts = np.asarray(c["data"]["points"], dtype=np.float64)  # (4, points, frames)
    n_points, n_frames = pts.shape[1], pts.shape[2]
    if n_points == 0:
        raise MarkerFileError(f"{path}: the C3D file holds no 3-D points (only analog data?)")
    if len(labels) < n_points:
        log.warning(
            "%s: %d points but %d labels; naming the rest P<i>", path, n_points, len(labels)
        )
        labels += [f"P{i + 1}" for i in range(len(labels), n_points)]
    labels = labels[:n_points]
    file_units = _param(group, "UNITS")
    file_unit = str(file_units[0]).strip() if file_units is not None else "mm"
    if units is None and not file_unit:
        file_unit = "mm"
    unit = units or file_unit
    scale = unit_scale_to_mm(unit, f"{path}: --units" if units else f"{path}: POINT:UNITS")
    xyz = np.transpose(pts[:3], (2, 1, 0)).copy()  # (frames, points, 3)
    meta = c["data"].get("meta_points", {})
    res = meta.get("residuals") if isinstance(meta, dict) else None
    if res is not None and np.shape(res) == (1, n_points, n_frames):
        xyz[np.transpose(np.asarray(res)[0]) < 0] = np.nan
    xyz *= scale
    if np.isinf(xyz).any():
        raise MarkerFileError(
            f"{path}: the 3-D points hold infinite values (a corrupt file, or a wrong POINT:UNITS)"
        )
    rate = _param(group, "RATE")
    try:
        rate_hz = float(np.asarray(rate).reshape(-1)[0]) if rate is not None else None
    except (TypeError, ValueError):
        rate_hz = float("nan")
    if rate_hz is not None and not (np.isfinite(rate_hz) and rate_hz > 0):
        log.warning("%s: POINT:RATE is %r, not a rate; treating it as unknown", path, rate)
        rate_hz = None
    first = int(c["header"]["points"].get("first_frame", 0))
    declared = _header_frames(path)
    if declared is not None and declared != n_frames:
        log.warning(
            "%s: the header says %d frames but the file holds %d; the file is probably truncated "
            "(an interrupted copy or download): using the %d frames it holds",
            path,
            declared,
            n_frames,
            n_frames,
        )
    log.debug("%s: %d frames, %d points, %s, %s Hz", path, n_frames, n_points, unit, rate_hz)
    return LabelledPoints(
        labels=labels,
        points=xyz,
        frame_numbers=np.arange(first, first + n_frames, dtype=np.int64),
        rate_hz=rate_hz,
        source=str(path),
        source_units=unit,
    )
