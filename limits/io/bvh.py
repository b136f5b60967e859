"""BVH skeleton animations: joint positions by forward kinematics, then our arm markers.

Conventions, written down once
------------------------------
* Each joint has an ``OFFSET`` (its position in the parent's frame) and ``CHANNELS``; the channel
  order is the joint's own and may differ between joints (``Zrotation Yrotation Xrotation`` for
  most CMU joints, ``Zrotation Xrotation Yrotation`` for the arms). Rotation channels compose in
  the order listed as intrinsic rotations, ``R = R_first · R_second · R_third``
  (scipy ``Rotation.from_euler("ZXY", …)`` with upper-case letters), angles in degrees.
* Local transform: translate by ``OFFSET`` plus any position channels, then rotate:
  ``p_world(j) = p_world(parent) + R_world(parent) · (offset_j + t_j)``,
  ``R_world(j) = R_world(parent) · R_local(j)``. Column vectors.
* ``End Site`` blocks become pseudo-joints named ``<parent>_End`` (position only).
* BVH files do not state their length unit. The default is metres; CMU conversions are usually
  in the ASF unit (1/0.45 inch ≈ 56.4 mm; ``units="cmu"``), others in centimetres or inches.
  An upper arm far from human size is logged as a warning naming the ``--units`` to pass.

Arm markers from a chain: ``shoulder`` is the named joint's position, ``elbow`` its child's,
``wrist`` its grandchild's (first child when there are several), and ``neck`` the position of the
shoulder's grandparent (for CMU, RightShoulder → RightCollar → the upper spine) when it exists.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from armtrack.limits.io.common import (
    UNIT_TO_MM,
    LabelledPoints,
    MarkerData,
    MarkerFileError,
    warn_if_not_human_sized,
)
from armtrack.limits.io.markerset import MarkerSet, apply_markerset

__all__ = [
    "BvhSkeleton",
    "bvh_forward_kinematics",
    "parse_bvh",
    "read_bvh_markers",
    "read_bvh_points",
]

log = logging.getLogger(__name__)

#: The CMU ASF length unit (ASF ``length 0.45``: 1/0.45 inch), in millimetres.
CMU_UNIT_MM = 25.4 / 0.45

_AXES = {"xrotation": "X", "yrotation": "Y", "zrotation": "Z"}
_POS = {"xposition": 0, "yposition": 1, "zposition": 2}


@dataclass(frozen=True)
class BvhSkeleton:
    """A parsed BVH file.

    Attributes:
        names: joint names in file order (End Sites as ``<parent>_End``).
        parents: ``(joints,)`` index of each joint's parent, −1 for the root.
        offsets: ``(joints, 3)`` offsets in the file's unit.
        channels: per joint, its channel names in file order (empty for End Sites).
        motion: ``(frames, total_channels)`` channel values (degrees / file unit).
        frame_time: seconds per frame.
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[list[str]]
    motion: np.ndarray
    frame_time: float

    def children(self, j: int) -> list[int]:
        """Indices of the joints whose parent is ``j``."""
        return [int(i) for i in np.nonzero(self.parents == j)[0]]


def _err(path: Path, line: int, msg: str) -> MarkerFileError:
    return MarkerFileError(f"{path}, line {line}: {msg}")


def parse_bvh(path: str | Path) -> BvhSkeleton:
    """Parse a BVH file's HIERARCHY and MOTION sections.

    Raises:
        MarkerFileError: malformed hierarchy (unbalanced braces, unknown channels, bad numbers) or
            a MOTION block whose value count is not frames × channels; the message names the line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig", errors="replace")
    except FileNotFoundError:
        raise MarkerFileError(f"{path}: file not found; check the path") from None
    lines = text.splitlines()
    tokens = [(i + 1, tok) for i, line in enumerate(lines) for tok in line.split()]
    if not tokens or tokens[0][1].upper() != "HIERARCHY":
        raise MarkerFileError(f"{path}, line 1: expected a BVH file starting with 'HIERARCHY'")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    stack: list[int] = []
    pending: int | None = None  # joint declared, waiting for its '{'
    k = 1
    motion_at = None

    def nums(k: int, count: int) -> list[float]:
        try:
            out = [float(tokens[k + i][1]) for i in range(count)]
            if not np.isfinite(out).all():
                raise ValueError
            return out
        except (IndexError, ValueError):
            ln = tokens[min(k, len(tokens) - 1)][0]
            raise _err(path, ln, f"expected {count} numbers") from None

    while k < len(tokens):
        ln, tok = tokens[k]
        up = tok.upper()
        if up in ("ROOT", "JOINT"):
            if k + 1 >= len(tokens):
                raise _err(path, ln, f"{tok} without a name")
            if up == "ROOT" and stack:
                raise _err(path, ln, "ROOT inside another joint")
            if up == "JOINT" and not stack:
                raise _err(path, ln, "JOINT outside a ROOT block")
            names.append(tokens[k + 1][1])
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append([])
            pending = len(names) - 1
            k += 2
        elif up == "END":
            if not stack:
                raise _err(path, ln, "End Site outside a joint")
            names.append(f"{names[stack[-1]]}_End")
            parents.append(stack[-1])
            offsets.append([0.0, 0.0, 0.0])
            channels.append([])
            pending = len(names) - 1
            k += 2  # 'End' 'Site'
        elif tok == "{":
            if pending is None:
                raise _err(path, ln, "'{' without a ROOT, JOINT or End Site")
            stack.append(pending)
            pending = None
            k += 1
        elif tok == "}":
            if not stack:
                raise _err(path, ln, "unbalanced '}'")
            stack.pop()
            k += 1
        elif up == "OFFSET":
            if not stack:
                raise _err(path, ln, "OFFSET outside a joint")
            offsets[stack[-1]] = nums(k + 1, 3)
            k += 4
        elif up == "CHANNELS":
            if not stack:
                raise _err(path, ln, "CHANNELS outside a joint")
            try:
                n = int(tokens[k + 1][1])
            except (IndexError, ValueError):
                raise _err(path, ln, "CHANNELS must be followed by a count") from None
            chans = [t for _, t in tokens[k + 2 : k + 2 + n]]
            bad = [c for c in chans if c.lower() not in _AXES and c.lower() not in _POS]
            if len(chans) != n or bad:
                raise _err(
                    path,
                    ln,
                    f"expected {n} channels among X/Y/Z position/rotation, got {' '.join(chans)}",
                )
            channels[stack[-1]] = chans
            k += 2 + n
        elif up == "MOTION":
            motion_at = k
            break
        else:
            raise _err(path, ln, f"unexpected {tok!r} in HIERARCHY")
    if stack or pending is not None:
        raise MarkerFileError(
            f"{path}: unbalanced braces in HIERARCHY (a joint block is not closed)"
        )
    if not names:
        raise MarkerFileError(f"{path}: no ROOT joint in HIERARCHY")
    if motion_at is None:
        raise MarkerFileError(
            f"{path}: no MOTION section; expected 'MOTION', 'Frames: N', 'Frame Time: T'"
        )
    # MOTION header: "Frames: N" then "Frame Time: T", then the values.
    k = motion_at + 1
    try:
        if tokens[k][1].lower() != "frames:":
            raise ValueError
        n_frames = int(tokens[k + 1][1])
        if [t.lower() for _, t in tokens[k + 2 : k + 4]] != ["frame", "time:"]:
            raise ValueError
        frame_time = float(tokens[k + 4][1])
    except (IndexError, ValueError):
        ln = tokens[min(k, len(tokens) - 1)][0]
        raise _err(path, ln, "expected 'Frames: N' and 'Frame Time: T' after MOTION") from None
    first_line = tokens[k + 4][0] + 1
    n_ch = sum(len(c) for c in channels)
    body = " ".join(lines[first_line - 1 :]).split()
    if len(body) != n_frames * n_ch:
        raise MarkerFileError(
            f"{path}: MOTION holds {len(body)} values but Frames: {n_frames} × {n_ch} channels = "
            f"{n_frames * n_ch}; the file is truncated or the hierarchy's CHANNELS do not match"
        )
    try:
        motion = np.asarray(body, dtype=np.float64).reshape(n_frames, n_ch)
    except ValueError:
        raise MarkerFileError(f"{path}: MOTION holds values that are not numbers") from None
    if not np.isfinite(motion).all():
        raise MarkerFileError(f"{path}: MOTION holds values that are not finite numbers (nan, inf)")
    if not (np.isfinite(frame_time) and 1e-9 < frame_time < 1e9):
        raise _err(
            path,
            tokens[k + 4][0],
            f"Frame Time must be a positive number of seconds, got {frame_time}",
        )
    return BvhSkeleton(
        names=names,
        parents=np.asarray(parents, dtype=np.int64),
        offsets=np.asarray(offsets, dtype=np.float64),
        channels=channels,
        motion=motion,
        frame_time=frame_time,
    )


def bvh_forward_kinematics(skel: BvhSkeleton) -> np.ndarray:
    """World positions ``(frames, joints, 3)`` of every joint, in the file's unit.

    Example:
        >>> s = BvhSkeleton(["root", "child"], np.array([-1, 0]), np.array([[0.0, 0, 0], [1, 0, 0]]),
        ...                 [["Zrotation"], []], np.array([[90.0]]), 0.1)
        >>> bvh_forward_kinematics(s).round(6).tolist()
        [[[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]]
    """
    from scipy.spatial.transform import Rotation

    n, nj = skel.motion.shape[0], len(skel.names)
    pos = np.zeros((n, nj, 3))
    rot = np.zeros((n, nj, 3, 3))
    col = 0
    for j in range(nj):
        chans = skel.channels[j]
        vals = skel.motion[:, col : col + len(chans)]
        col += len(chans)
        trans = np.broadcast_to(skel.offsets[j], (n, 3)).copy()
        seq, angles = "", []
        for c, name in enumerate(chans):
            low = name.lower()
            if low in _POS:
                trans[:, _POS[low]] += vals[:, c]
            else:
                seq += _AXES[low]
                angles.append(vals[:, c])
        local = (
            Rotation.from_euler(seq, np.stack(angles, axis=1), degrees=True).as_matrix()
            if seq
            else np.broadcast_to(np.eye(3), (n, 3, 3))
        )
        p = int(skel.parents[j])
        if p < 0:
            pos[:, j] = trans
            rot[:, j] = local
        else:
            pos[:, j] = pos[:, p] + np.einsum("fij,fj->fi", rot[:, p], trans)
            rot[:, j] = rot[:, p] @ local
    return pos


#: The length units a BVH file may be in (mm per unit); BVH does not record its own.
BVH_UNITS = {**UNIT_TO_MM, "cmu": CMU_UNIT_MM}


def _bvh_scale(units: str, path: Path) -> float:
    key = str(units).strip().lower()
    key = {"millimeters": "mm", "millimetres": "mm", "meters": "m", "metres": "m"}.get(key, key)
    if key not in BVH_UNITS:
        raise MarkerFileError(
            f"{path}: --units: unknown length unit {units!r} (BVH states none); expected one of "
            f"{', '.join(BVH_UNITS)}"
        )
    return BVH_UNITS[key]


def read_bvh_points(path: str | Path, *, units: str = "m") -> LabelledPoints:
    """Every joint's world position as a labelled point (labels = joint names), in mm.

    Args:
        path: the ``.bvh`` file.
        units: the file's length unit, which BVH does not record: ``"m"`` (default), ``"cm"``,
            ``"mm"``, ``"in"`` or ``"cmu"`` (the CMU ASF unit, 1/0.45 inch).
    """
    path = Path(path)
    scale = _bvh_scale(units, path)
    return _points(parse_bvh(path), path, units, scale)


def _points(skel: BvhSkeleton, path: Path, units: str, scale: float) -> LabelledPoints:
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused just below
        pos = bvh_forward_kinematics(skel) * scale
    if not np.isfinite(pos).all():
        raise MarkerFileError(
            f"{path}: joint positions overflow (OFFSET or position channels too large for {units})"
        )
    return LabelledPoints(
        labels=list(skel.names),
        points=pos,
        frame_numbers=np.arange(pos.shape[0], dtype=np.int64),
        rate_hz=_rate(skel.frame_time),
        source=str(path),
        source_units=units,
    )


def _rate(frame_time: float) -> float:
    """``1 / frame_time``, rounded when the file's frame time is a rounded ``1/N`` (``.0083333``)."""
    rate = 1.0 / frame_time
    return float(round(rate)) if abs(rate - round(rate)) < 1e-3 * rate else rate


def _find_joint(names: list[str], joint: str, path: Path) -> int:
    if joint in names:
        return names.index(joint)
    hits = [i for i, nm in enumerate(names) if nm.casefold() == joint.casefold()]
    if len(hits) == 1:
        return hits[0]
    real = [nm for nm in names if not nm.endswith("_End")]
    raise MarkerFileError(
        f"{path}: no joint named {joint!r}; the skeleton has {', '.join(real)}. "
        f"Pass --joint with the shoulder joint's name"
    )


def read_bvh_markers(
    path: str | Path,
    *,
    markerset: MarkerSet | None = None,
    units: str = "m",
    joint: str | None = None,
    side: Literal["right", "left"] = "right",
) -> MarkerData:
    """Our arm markers from a BVH file (see the module docstring for the chain rule).

    Args:
        path: the ``.bvh`` file.
        markerset: when given, maps our names to joint names instead of following a chain.
        units: the file's length unit (``"m"`` default; BVH does not record it).
        joint: the shoulder joint; default ``RightShoulder`` (``LeftShoulder`` for ``side="left"``).
        side: picks the default joint.

    Returns:
        :class:`MarkerData` in mm, ``labels`` naming the joints used.

    Raises:
        MarkerFileError: a malformed file, an unknown joint, or a joint without child and grandchild.
    """
    path = Path(path)
    scale = _bvh_scale(units, path)
    skel = parse_bvh(path)
    raw = _points(skel, path, units, scale)
    if markerset is not None:
        if joint is not None:
            raise ValueError(
                "joint: give either a marker set or a shoulder joint for a BVH file, not both"
            )
        return apply_markerset(raw, markerset)
    skel_parents = skel.parents
    names = raw.labels
    j = _find_joint(names, joint or ("RightShoulder" if side == "right" else "LeftShoulder"), path)
    chain = [j]
    for what in ("elbow", "wrist"):
        kids = [int(i) for i in np.nonzero(skel_parents == chain[-1])[0]]
        if not kids:
            raise MarkerFileError(
                f"{path}: joint {names[chain[-1]]!r} has no child joint to serve as the {what}; "
                f"--joint must name the shoulder (the joint above the elbow)"
            )
        if len(kids) > 1:
            log.warning(
                "%s: %s has several children (%s); using %s as the %s",
                path,
                names[chain[-1]],
                ", ".join(names[i] for i in kids),
                names[kids[0]],
                what,
            )
        chain.append(kids[0])
    markers = {
        k: raw.points[:, i, :].copy()
        for k, i in zip(("shoulder", "elbow", "wrist"), chain, strict=True)
    }
    labels = {k: [names[i]] for k, i in zip(("shoulder", "elbow", "wrist"), chain, strict=True)}
    gp = int(skel_parents[skel_parents[j]]) if skel_parents[j] >= 0 else -1
    if gp >= 0:
        markers["neck"] = raw.points[:, gp, :].copy()
        labels["neck"] = [names[gp]]
    warn_if_not_human_sized(
        markers, source=str(path), units=units, scale=scale, choices=BVH_UNITS, logger=log
    )
    return MarkerData(
        markers=markers,
        frame_numbers=raw.frame_numbers,
        rate_hz=raw.rate_hz,
        source=str(path),
        labels=labels,
        units="mm",
        source_units=units,
    )
