"""Our marker CSV format: :func:`read_markers_csv` and :func:`write_markers_csv`.

The format (a contract other tools rely on, keep it exact)::

    frame,shoulder_x,shoulder_y,shoulder_z,elbow_x,elbow_y,elbow_z,wrist_x,wrist_y,wrist_z
    1,0.000,0.000,0.000,0.000,-300.000,0.000,250.000,-300.000,0.000
    2,,,,0.000,-300.000,0.000,250.000,-300.000,0.000

* the first column is ``frame`` (integer frame numbers, each once), then one
  ``<name>_x, <name>_y, <name>_z`` triplet per marker, in that order;
* fitting needs ``shoulder``, ``elbow`` and ``wrist``; ``neck``, ``IJ``, ``PX``, ``C7`` and ``T8``
  are optional; any other name is kept too. Names match whatever their case (``SHOULDER_X`` is
  ``shoulder``), as C3D and TRC labels do; two names equal but for case are an error;
* positions are in millimetres (``units="m"`` reads a file written in metres and converts);
* an empty cell (or ``nan``) is a missing value.
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from armtrack.checks import as_float_tensor, check_last_dims
from armtrack.fileio import atomic_write
from armtrack.limits.io.common import (
    OUR_MARKERS,
    UNIT_TO_MM,
    MarkerData,
    MarkerFileError,
    unit_scale_to_mm,
)

__all__ = [
    "OUR_MARKERS",
    "UNIT_TO_MM",
    "MarkerData",
    "MarkerFileError",
    "read_markers_csv",
    "unit_scale_to_mm",
    "write_markers_csv",
]

log = logging.getLogger(__name__)

#: Our names by their case-folded spelling: a CSV header ``SHOULDER_x`` or ``ij_x`` reads as ours.
_OURS_FOLDED = {name.casefold(): name for name in OUR_MARKERS}


def _as_positions(v: object, name: str, n: int | None) -> np.ndarray:
    if not isinstance(v, torch.Tensor):
        arr = np.asarray(v)
        v = arr.astype(np.float64) if arr.dtype.kind in "iu" else arr
    t = as_float_tensor(v, f"markers[{name!r}]", dtype=torch.float64)
    check_last_dims(t, f"markers[{name!r}]", (3,), "marker positions, one row per frame")
    if t.ndim != 2:
        raise ValueError(f"markers[{name!r}]: expected shape (frames, 3), got {tuple(t.shape)}")
    if n is not None and t.shape[0] != n:
        raise ValueError(
            f"markers[{name!r}]: expected {n} frames like the other markers, got {t.shape[0]}"
        )
    return t.detach().cpu().numpy()


def write_markers_csv(
    path: str | Path,
    markers: Mapping[str, object],
    frame_numbers: object | None = None,
    *,
    decimals: int = 3,
) -> None:
    """Write marker trajectories in our CSV format (atomically; NaN → empty cell).

    Args:
        path: the file to write.
        markers: name → ``(frames, 3)`` positions in millimetres (numpy or torch, NaN = missing).
            Names must be non-empty and contain no comma, quote or line break.
        frame_numbers: ``(frames,)`` integer frame numbers; default ``0 … frames−1``.
        decimals: digits after the decimal point.

    Raises:
        ValueError: bad names, shapes that disagree, or non-integer frame numbers.
        TypeError: positions that are not numbers.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "m.csv"
        >>> write_markers_csv(p, {"shoulder": [[0.0, 1.5, float("nan")]]}, [7], decimals=1)
        >>> p.read_text()
        'frame,shoulder_x,shoulder_y,shoulder_z\\n7,0.0,1.5,\\n'
    """
    if not isinstance(markers, Mapping) or not markers:
        raise ValueError("markers: expected a non-empty mapping of name → (frames, 3) positions")
    if not isinstance(decimals, int) or isinstance(decimals, bool) or not 0 <= decimals <= 17:
        raise ValueError(f"decimals: expected an integer in [0, 17], got {decimals!r}")
    arrays: dict[str, np.ndarray] = {}
    n: int | None = None
    for name, v in markers.items():
        if not isinstance(name, str) or not name.strip() or any(c in name for c in ',"\r\n'):
            raise ValueError(
                f"markers: marker name {name!r} cannot be written; use a non-empty name without "
                f"commas, quotes or line breaks"
            )
        arrays[name] = _as_positions(v, name, n)
        n = arrays[name].shape[0]
    n = int(n or 0)
    if frame_numbers is None:
        frames = np.arange(n, dtype=np.int64)
    else:
        f = np.asarray(frame_numbers)
        if f.shape != (n,):
            raise ValueError(
                f"frame_numbers: expected shape ({n},) like the markers, got {f.shape}"
            )
        if f.dtype.kind == "f" and not (np.isfinite(f).all() and (f == np.round(f)).all()):
            raise ValueError("frame_numbers: expected whole numbers, got fractional or NaN values")
        if f.dtype.kind not in "iuf":
            raise TypeError(f"frame_numbers: expected integers, got dtype {f.dtype}")
        frames = f.astype(np.int64)
    header = ["frame"] + [f"{name}_{ax}" for name in arrays for ax in "xyz"]
    block = np.concatenate([arrays[k] for k in arrays], axis=1) if arrays else np.zeros((n, 0))
    fmt = f"{{:.{decimals}f}}"
    with atomic_write(path, newline="") as fh:
        fh.write(",".join(header) + "\n")
        for i in range(n):
            cells = [str(int(frames[i]))]
            cells += ["" if not math.isfinite(x) else fmt.format(x) for x in block[i].tolist()]
            fh.write(",".join(cells) + "\n")
    log.debug("wrote %d frames of %d markers to %s", n, len(arrays), path)


def _parse_header(path: Path, header: list[str], line: int) -> list[str]:
    """Marker names from the header row; raises naming the line and the column."""
    where = f"{path}, line {line}"
    if not header or header[0].strip().lower() != "frame":
        got = header[0].strip() if header else ""
        raise MarkerFileError(
            f"{where}, column 1: expected the header to start with 'frame', got {got!r}; "
            f"the format is frame,<name>_x,<name>_y,<name>_z,…"
        )
    cols = [c.strip() for c in header[1:]]
    if len(cols) % 3:
        raise MarkerFileError(
            f"{where}: expected x/y/z triplets after 'frame', got {len(cols)} columns "
            f"({len(cols) % 3} left over at the end: {', '.join(cols[-(len(cols) % 3) :])}); "
            f"write each marker as <name>_x,<name>_y,<name>_z"
        )
    names: list[str] = []
    for k in range(0, len(cols), 3):
        trip = cols[k : k + 3]
        base = trip[0][:-2] if trip[0].lower().endswith("_x") else None
        want = [f"{base}_x", f"{base}_y", f"{base}_z"] if base else None
        if not base or [c.lower() for c in trip] != [w.lower() for w in want]:
            col = k + 2
            raise MarkerFileError(
                f"{where}, column {col}: expected an x/y/z triplet <name>_x,<name>_y,<name>_z, "
                f"got {','.join(trip)}; keep each marker's three columns together and in order"
            )
        folded = [n.casefold() for n in names]
        if base.casefold() in folded:
            first = folded.index(base.casefold())
            what = (
                f"duplicate marker name {base!r} (first at column {3 * first + 2})"
                if names[first] == base
                else f"marker {base!r} is ambiguous: names match whatever their case, and column "
                f"{3 * first + 2} is {names[first]!r}"
            )
            raise MarkerFileError(
                f"{where}, column {k + 2}: {what}; give each marker one triplet with a unique name"
            )
        names.append(base)
    return names


def _duplicate_frames(path: Path, frames: np.ndarray, lines: list[int]) -> None:
    """Raise naming the frame numbers that occur more than once (and their lines)."""
    values, counts = np.unique(frames, return_counts=True)
    dup = values[counts > 1]
    if not dup.size:
        return
    shown = []
    for f in dup[:5].tolist():
        at = [str(lines[i]) for i in np.nonzero(frames == f)[0][:3]]
        shown.append(f"{f} (lines {', '.join(at)})")
    more = f" and {dup.size - 5} more" if dup.size > 5 else ""
    raise MarkerFileError(
        f"{path}: duplicate frame numbers {'; '.join(shown)}{more}; each frame must appear once "
        f"(remove the repeated rows or renumber the frames)"
    )


def read_markers_csv(path: str | Path, *, units: Literal["mm", "m"] = "mm") -> MarkerData:
    """Read a marker CSV in our format (see the module docstring).

    Args:
        path: the CSV file.
        units: the unit the file is written in: ``"mm"`` (default) or ``"m"`` (converted to mm).

    Returns:
        :class:`MarkerData` with the file's names (ours in our spelling: ``Shoulder`` →
        ``shoulder``, ``ij`` → ``IJ``; ``labels`` keeps the header's), positions in millimetres,
        ``rate_hz=None``.

    Raises:
        MarkerFileError: (a ``ValueError``) the file is empty, its header or a cell is bad, or a
            frame number repeats; the message names the file, line and column.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "m.csv"
        >>> _ = p.write_text("frame,wrist_x,wrist_y,wrist_z\\n1,0.1,0.2,\\n")
        >>> d = read_markers_csv(p, units="m")
        >>> d.markers["wrist"].tolist(), d.frame_numbers.tolist()
        ([[100.0, 200.0, nan]], [1])
    """
    path = Path(path)
    if units not in ("mm", "m"):
        raise MarkerFileError(
            f"units={units!r} (--units): a marker CSV is in 'mm' or 'm'; pass --units mm or --units m"
        )
    scale = UNIT_TO_MM[units]
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise MarkerFileError(f"{path}: file not found; check the path") from None
    except UnicodeDecodeError as err:
        raise MarkerFileError(
            f"{path}: not UTF-8 text ({err.reason} at byte {err.start}); save it as UTF-8"
        ) from None
    rows = [r for r in csv.reader(text.splitlines())]
    # Keep line numbers: drop only fully blank lines, remembering where each row came from.
    numbered = [(i + 1, r) for i, r in enumerate(rows) if any(c.strip() for c in r)]
    if not numbered:
        raise MarkerFileError(
            f"{path}: the file is empty; expected a header line frame,<name>_x,<name>_y,<name>_z,… "
            f"and one line per frame"
        )
    first_line, header = numbered[0]
    names = _parse_header(path, header, first_line)
    ncol = 1 + 3 * len(names)
    n = len(numbered) - 1
    frames = np.empty(n, dtype=np.int64)
    data = np.full((n, 3 * len(names)), np.nan)
    for j, (line, row) in enumerate(numbered[1:]):
        if len(row) != ncol:
            raise MarkerFileError(
                f"{path}, line {line}: expected {ncol} cells like the header, got {len(row)}; "
                f"every row needs a frame number and three cells per marker (empty = missing)"
            )
        cell = row[0].strip()
        try:
            fv = float(cell)
            if not math.isfinite(fv) or fv != round(fv) or abs(fv) > 2**62:
                raise ValueError
            frames[j] = int(fv)
        except ValueError:
            raise MarkerFileError(
                f"{path}, line {line}, column 1 (frame): expected an integer frame number, got {cell!r}"
            ) from None
        for c in range(1, ncol):
            cell = row[c].strip()
            if not cell:
                continue
            try:
                v = float(cell)
            except ValueError:
                v = math.inf
            if math.isinf(v):
                col = f"{names[(c - 1) // 3]}_{'xyz'[(c - 1) % 3]}"
                raise MarkerFileError(
                    f"{path}, line {line}, column {c + 1} ({col}): expected a number or an empty "
                    f"cell for a missing value, got {cell!r}"
                )
            data[j, c - 1] = v
    _duplicate_frames(path, frames, [line for line, _ in numbered[1:]])
    ours = [_OURS_FOLDED.get(name.casefold(), name) for name in names]
    with np.errstate(over="ignore"):  # an overflow is refused just below
        markers = {name: data[:, 3 * k : 3 * k + 3] * scale for k, name in enumerate(ours)}
    for name, v in markers.items():
        if np.isinf(v).any():
            raise MarkerFileError(
                f"{path}: marker {name!r} has values too large for numbers once converted from "
                f"{units} to mm; check the cells and the unit (--units)"
            )
    log.debug("read %d frames of %d markers from %s", n, len(names), path)
    return MarkerData(
        markers=markers,
        frame_numbers=frames,
        rate_hz=None,
        source=str(path),
        labels={name: [label] for name, label in zip(ours, names, strict=True)},
        units="mm",
        source_units=units,
    )
