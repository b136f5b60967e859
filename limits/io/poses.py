"""Pose tables to check against a fitted model, and a writer for result tables.

A poses file is either

* a quaternion table, header ``frame,w,x,y,z`` (real part first, the shoulder rotation in the
  model's reference frame); a row with an empty, NaN or infinite cell, or a quaternion that is
  zero or far from unit norm, cannot be evaluated: its quaternion is NaN and its reason says why;
  rows within ``1e-3`` of unit norm are normalised; or
* any marker file :func:`armtrack.limits.io.read_markers` accepts (the caller computes shoulder frames).
"""

from __future__ import annotations

import csv
import io
import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from armtrack.fileio import atomic_write
from armtrack.limits.io.common import MarkerData, MarkerFileError
from armtrack.limits.io.read import read_markers

__all__ = ["QUATERNION_HEADER", "Poses", "read_poses", "write_rows_csv"]

log = logging.getLogger(__name__)

#: The header of a quaternion pose table.
QUATERNION_HEADER = ("frame", "w", "x", "y", "z")

_UNIT_TOL = 1e-3


@dataclass(frozen=True)
class Poses:
    """What a poses file holds.

    Attributes:
        kind: ``"quaternions"`` or ``"markers"``.
        frame_numbers: ``(n,)`` int64.
        quaternions: ``(n, 4)`` float64 (w, x, y, z), NaN rows where ``reasons`` is not empty;
            ``None`` for marker files.
        reasons: per row, ``""`` when it can be evaluated, else why not (quaternion tables only;
            empty list for marker files, whose frames the caller computes).
        markers: the :class:`MarkerData` for marker files, else ``None``.
        source: the file path.
    """

    kind: Literal["quaternions", "markers"]
    frame_numbers: np.ndarray
    quaternions: np.ndarray | None
    reasons: list[str] = field(default_factory=list)
    markers: MarkerData | None = None
    source: str = ""


def _first_row(path: Path) -> list[str] | None:
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:
            for row in csv.reader(f):
                if any(c.strip() for c in row):
                    return [c.strip().lower() for c in row]
    except FileNotFoundError:
        raise MarkerFileError(f"{path}: file not found; check the path") from None
    except UnicodeDecodeError as err:
        raise MarkerFileError(
            f"{path}: not UTF-8 text ({err.reason} at byte {err.start}); save it as UTF-8"
        ) from None
    return None


def _read_quaternions(path: Path) -> Poses:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as err:
        raise MarkerFileError(
            f"{path}: not UTF-8 text ({err.reason} at byte {err.start}); save it as UTF-8"
        ) from None
    rows = list(csv.reader(text.splitlines()))
    numbered = [(i + 1, r) for i, r in enumerate(rows) if any(c.strip() for c in r)]
    body = numbered[1:]
    n = len(body)
    frames = np.empty(n, dtype=np.int64)
    quats = np.full((n, 4), np.nan)
    reasons = [""] * n
    for j, (line, row) in enumerate(body):
        if len(row) != 5:
            raise MarkerFileError(
                f"{path}, line {line}: expected 5 cells (frame,w,x,y,z), got {len(row)}"
            )
        cells = [c.strip() for c in row]
        try:
            fv = float(cells[0])
            if not math.isfinite(fv) or fv != round(fv) or abs(fv) > 2**62:
                raise ValueError
        except ValueError:
            raise MarkerFileError(
                f"{path}, line {line}, column 1 (frame): expected an integer frame number, got {cells[0]!r}"
            ) from None
        frames[j] = int(fv)
        q = np.full(4, np.nan)
        for c in range(4):
            if not cells[c + 1]:
                continue
            try:
                q[c] = float(cells[c + 1])
            except ValueError:
                raise MarkerFileError(
                    f"{path}, line {line}, column {c + 2} ({'wxyz'[c]}): expected a number or an empty "
                    f"cell, got {cells[c + 1]!r}"
                ) from None
        bad = [QUATERNION_HEADER[c + 1] for c in range(4) if not math.isfinite(q[c])]
        if bad:
            reasons[j] = f"missing or non-finite {', '.join(bad)}"
            continue
        norm = float(np.linalg.norm(q))
        if norm < 1e-9:
            reasons[j] = "zero quaternion (no rotation)"
        elif abs(norm - 1.0) > _UNIT_TOL:
            reasons[j] = f"not a unit quaternion (norm {norm:.6g})"
        else:
            quats[j] = q / norm
    n_bad = sum(1 for r in reasons if r)
    if n_bad:
        log.info("%s: %d of %d rows cannot be evaluated", path, n_bad, n)
    return Poses("quaternions", frames, quats, reasons, None, str(path))


def _looks_like_quaternions(head: list[str]) -> bool:
    """A header ``frame`` then only the single letters w, x, y, z: meant as a quaternion table."""
    rest = head[1:]
    return head[:1] == ["frame"] and bool(rest) and set(rest) <= set(QUATERNION_HEADER[1:])


def _quaternion_header_error(path: Path, head: list[str]) -> None:
    got = ",".join(head)
    want = ",".join(QUATERNION_HEADER)
    missing = [c for c in QUATERNION_HEADER[1:] if c not in head[1:]]
    repeated = sorted({c for c in head[1:] if head[1:].count(c) > 1})
    if missing:
        which = "column" if len(missing) == 1 else "columns"
        raise MarkerFileError(
            f"{path}, line 1: a quaternion table needs the header {want} (real part first); "
            f"got {got}: missing {which} {', '.join(missing)}"
        )
    if repeated:
        raise MarkerFileError(
            f"{path}, line 1: a quaternion table needs the header {want} (real part first); "
            f"got {got}: column {', '.join(repeated)} appears more than once"
        )
    raise MarkerFileError(
        f"{path}, line 1: expected the quaternion header {want} (real part first), got {got}; "
        f"reorder the columns to (w, x, y, z)"
    )


def read_poses(
    path: str | Path,
    *,
    markerset: str | Path | Mapping[str, object] | None = None,
    units: str | None = None,
    joint: str | None = None,
    side: Literal["right", "left"] = "right",
) -> Poses:
    """Read a poses file: a ``frame,w,x,y,z`` quaternion table or any marker file.

    Args:
        path: the file.
        markerset, units, joint, side: passed to :func:`armtrack.limits.io.read_markers` for marker files
            (ignored for a quaternion table).

    Returns:
        :class:`Poses`.

    Raises:
        MarkerFileError: a quaternion header in another order, a malformed row, or any error of
            :func:`armtrack.limits.io.read_markers`.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "poses.csv"
        >>> _ = p.write_text("frame,w,x,y,z\\n1,1,0,0,0\\n2,,0,0,0\\n")
        >>> r = read_poses(p)
        >>> r.kind, r.quaternions[0].tolist(), r.reasons
        ('quaternions', [1.0, 0.0, 0.0, 0.0], ['', 'missing or non-finite w'])
    """
    path = Path(path)
    if path.suffix.lower() == ".csv":
        head = _first_row(path)
        if head is not None and _looks_like_quaternions(head):
            if tuple(head) == QUATERNION_HEADER:
                return _read_quaternions(path)
            _quaternion_header_error(path, head)
    data = read_markers(path, markerset=markerset, units=units, joint=joint, side=side)
    return Poses("markers", data.frame_numbers, None, [], data, str(path))


def _cell(v: object) -> str:
    if v is None:
        return ""
    if hasattr(v, "item") and getattr(v, "ndim", 1) == 0:
        v = v.item()  # numpy / torch scalars
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


def write_rows_csv(
    path: str | Path, header: Sequence[str], rows: Iterable[Sequence[object]]
) -> None:
    """Write a result table as CSV (atomically).

    Floats are written exactly (shortest round-trip form), NaN and ``None`` as empty cells,
    booleans as ``true`` / ``false``; cells are quoted where needed.

    Args:
        path: the file to write.
        header: column names.
        rows: one sequence of cells per row, each as long as ``header``.

    Raises:
        ValueError: an empty header or a row of another length (its index is named).

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "r.csv"
        >>> write_rows_csv(p, ["frame", "inside", "distance_deg"], [(1, True, 0.5), (2, False, float("nan"))])
        >>> p.read_text()
        'frame,inside,distance_deg\\n1,true,0.5\\n2,false,\\n'
    """
    header = list(header)
    if not header:
        raise ValueError("header: expected at least one column name")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for i, row in enumerate(rows):
        row = list(row)
        if len(row) != len(header):
            raise ValueError(
                f"rows[{i}]: expected {len(header)} cells like the header, got {len(row)}"
            )
        w.writerow([_cell(v) for v in row])
    with atomic_write(path, newline="") as f:
        f.write(buf.getvalue())
