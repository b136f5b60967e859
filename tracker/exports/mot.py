"""OpenSim ``.mot`` export of an upper-body sequence: joint angles in degrees, ISB conventions.

Columns (:data:`MOT_COLUMNS`), one row per frame with a pose (``time`` = frame / fps s; frames
without a pose are left out — OpenSim's tools take the time column as it is):

* ``thorax_tilt``, ``thorax_list``, ``thorax_rotation``: the thorax's rotation from upright and
  facing world +X, as OpenSim's pelvis: intrinsic Z-X-Y in the thorax axes (Z right: tilt, X
  forward: list, Y up: rotation, the heading); ``thorax_tx``, ``thorax_ty``, ``thorax_tz``: IJ
  in the world axes of the poses (Z up, or Y up with ``up="y"``), metres by default.
* per side (``_r``, ``_l``), the humerus in the thorax as the ISB Y-X-Y sequence (Wu et al.
  2005; OpenSim's MoBL-ARMS names): ``shoulder_elv_angle`` the plane of elevation (0 abduction,
  90 flexion), ``shoulder_elv`` the elevation (0 hanging, ≥ 0), ``shoulder_rot`` the axial
  rotation (internal +); then ``elbow_flexion`` and ``pro_sup`` (pronation +) from poses.json.
  The left arm is in the right-arm convention (mirrored), so a sign means the same movement on
  both sides. Plane and elevation equal :func:`armtrack.limits.rotations.decompose_swing_twist`'s;
  the axial rotation is ``−twist − plane`` there.

Angles are unwrapped over time (a column may leave ±180° rather than jump by 360°); at an
elevation of 0 the plane is undefined (Y-X-Y's gimbal lock) and carries the whole axial turn.
The header is ``name``, ``version=1``, ``nRows``, ``nColumns``, ``inDegrees=yes``, ``endheader``;
:func:`read_mot` reads it back.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from armtrack.errors import InputError
from armtrack.tracker.exports.upper import UPRIGHT_THORAX, UpperPoses, format_value, length_scale

__all__ = ["MOT_COLUMNS", "MotTable", "isb_shoulder_angles", "read_mot", "write_mot"]

_SIDE = ("shoulder_elv_angle", "shoulder_elv", "shoulder_rot", "elbow_flexion", "pro_sup")
#: The columns of :func:`write_mot`, in order.
MOT_COLUMNS = (
    "time",
    "thorax_tilt",
    "thorax_list",
    "thorax_rotation",
    "thorax_tx",
    "thorax_ty",
    "thorax_tz",
    *(f"{c}_{s}" for s in ("r", "l") for c in _SIDE),
)


@dataclass(frozen=True)
class MotTable:
    """A ``.mot`` file read back: ``header`` (key → value of the ``key=value`` lines),
    ``columns`` and ``data`` ``(rows, columns)`` float64."""

    name: str
    header: dict[str, str]
    columns: list[str]
    data: np.ndarray

    def column(self, name: str) -> np.ndarray:
        """The values ``(rows,)`` of one column (``KeyError`` naming the columns there)."""
        if name not in self.columns:
            raise KeyError(f"column {name!r}: expected one of {', '.join(self.columns)}")
        return self.data[:, self.columns.index(name)]


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def isb_shoulder_angles(q: np.ndarray) -> np.ndarray:
    """ISB Y-X-Y angles ``(..., 3)`` degrees (plane of elevation, elevation, axial rotation) of
    shoulder quaternions ``(..., 4)`` (w, x, y, z) in the ISB thorax frame, right-arm convention.

    The humerus frame is ISB's (Y from the elbow to the shoulder, Z the elbow's lateral axis; at
    :data:`armtrack.limits.rotations.REST_ROTATION`, arm hanging, all three are 0) and
    ``R = Ry(plane) · Rx(−elevation) · Ry(axial)``; ``q`` and ``−q`` give the same angles.

    Example:
        >>> import torch
        >>> from armtrack.limits.rotations import compose_swing_twist
        >>> q = compose_swing_twist(torch.tensor(90.0), torch.tensor(0.0), torch.tensor(0.0))
        >>> isb_shoulder_angles(q.numpy()).round(6).tolist()  # abduction
        [0.0, 90.0, 0.0]
    """
    from scipy.spatial.transform import Rotation

    from armtrack.limits.rotations import REST_ROTATION

    q = np.asarray(q, dtype=np.float64)
    R = Rotation.from_quat(q.reshape(-1, 4), scalar_first=True).as_matrix()
    R_isb = R @ REST_ROTATION.numpy().T  # the arm frame (a1 along, a2 hinge) → ISB's humerus
    with warnings.catch_warnings():  # elevation 0: scipy still returns an exact decomposition
        warnings.simplefilter("ignore", UserWarning)
        a, b, c = Rotation.from_matrix(R_isb).as_euler("YXY", degrees=True).T
    # (a, b, c) ≡ (a + 180, −b, c + 180): the ISB form with Rx(−elevation), elevation ≥ 0.
    out = np.stack((_wrap(a + 180.0), b, _wrap(c + 180.0)), axis=-1)
    return (out + 0.0).reshape(*q.shape[:-1], 3)


def _thorax_angles(R_world_thorax: np.ndarray, up: str) -> np.ndarray:
    """``(N, 3)`` tilt, list, rotation (degrees) of thorax rotations ``(N, 3, 3)``."""
    from scipy.spatial.transform import Rotation

    R_ref = UPRIGHT_THORAX[up].T @ R_world_thorax
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return Rotation.from_matrix(R_ref).as_euler("ZXY", degrees=True)


def write_mot(poses: UpperPoses, path: str | Path, *, units: str = "m") -> Path:
    """Write ``poses`` as an OpenSim motion file (module docstring), atomically.

    Args:
        poses: from :func:`armtrack.tracker.exports.upper.read_upper_poses`.
        path: the ``.mot`` to write (its folder is created).
        units: the thorax translation's unit, ``"m"`` (OpenSim's) or ``"mm"``.

    Returns:
        ``path``.
    """
    from armtrack.fileio import atomic_write

    scale, dec = length_scale(units)
    path = Path(path)
    has = poses.has_pose
    cols = [
        poses.frames[has] / poses.fps,
        *np.unwrap(_thorax_angles(poses.R_world_thorax[has], poses.up), period=360.0, axis=0).T,
        *(poses.thorax_mm[has] * scale).T,
    ]
    for side in range(2):
        sh = np.unwrap(isb_shoulder_angles(poses.shoulder_q[has, side]), period=360.0, axis=0)
        cols += [*sh.T, poses.elbow_deg[has, side], poses.pronation_deg[has, side]]
    data = np.stack(cols, axis=1)
    digits = [6, 6, 6, 6, dec, dec, dec, *[6] * 10]
    with atomic_write(path, newline="") as f:
        f.write(f"{path.stem}\nversion=1\nnRows={len(data)}\nnColumns={len(MOT_COLUMNS)}\n")
        f.write("inDegrees=yes\nendheader\n" + "\t".join(MOT_COLUMNS) + "\n")
        for row in data:
            f.write("\t".join(format_value(float(v), d) for v, d in zip(row, digits, strict=True)))
            f.write("\n")
    return path


def read_mot(path: str | Path) -> MotTable:
    """Read an OpenSim ``.mot`` / ``.sto`` table (the header, the column labels, the rows).

    Raises:
        InputError: no ``endheader``, rows of the wrong length or not numbers, or ``nRows`` /
            ``nColumns`` that disagree with the table; the message names the line.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found; check the path") from None
    try:
        end = [ln.strip().lower() for ln in lines].index("endheader")
    except ValueError:
        raise InputError(f"{path}: no 'endheader' line; not an OpenSim .mot/.sto file") from None
    name, header = "", {}
    for ln in lines[:end]:
        if "=" in ln:
            k, v = ln.split("=", 1)
            header[k.strip()] = v.strip()
        elif ln.strip() and not name:
            name = ln.strip()
    if end + 1 >= len(lines):
        raise InputError(f"{path}: no column labels after endheader (line {end + 1})")
    columns = lines[end + 1].split("\t") if "\t" in lines[end + 1] else lines[end + 1].split()
    rows = []
    for i, ln in enumerate(lines[end + 2 :], start=end + 3):
        if not ln.strip():
            continue
        cells = ln.split()
        if len(cells) != len(columns):
            raise InputError(f"{path}, line {i}: {len(cells)} values, expected {len(columns)}")
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            raise InputError(f"{path}, line {i}: expected numbers, got {ln[:60]!r}") from None
    data = np.array(rows, dtype=np.float64).reshape(-1, len(columns))
    for key, n in (("nRows", len(data)), ("nColumns", len(columns))):
        if key in header and not (header[key].isdigit() and int(header[key]) == n):
            raise InputError(f"{path}: {key}={header[key]} but the table has {n}")
    return MotTable(name=name, header=header, columns=[c.strip() for c in columns], data=data)
