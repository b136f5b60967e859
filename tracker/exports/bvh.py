"""BVH export of an upper-body sequence (Blender, MotionBuilder): a skeleton with the fitted sizes.

Skeleton (joints named by where they sit, so that
:func:`armtrack.limits.io.bvh.read_bvh_markers` finds ``RightShoulder`` → elbow → wrist)::

    Thorax (root, at IJ: Xposition Yposition Zposition + rotations)
      RightShoulder → RightElbow → RightWrist → End Site (hand tip)
      LeftShoulder  → LeftElbow  → LeftWrist  → End Site

Offsets are the fitted sizes: each shoulder's position in the thorax, then the upper arm, forearm
and hand lengths. The **rest pose** (every channel 0) is a T-pose: the thorax upright facing
world +X, the arms straight out to the sides, palms down; every joint's frame is then aligned
with the world axes (offsets in world axes, as BVH tools expect). A joint's channels are its
rotation from its parent, ``Zrotation Xrotation Yrotation`` for every joint (intrinsic ZXY,
degrees, scipy ``from_euler("ZXY")``), unwrapped over time so curves do not jump by 360°; the
BVH's forward kinematics gives back the fitted joints (to ~1e-5 mm, the file's decimals).
Near the order's gimbal lock (with Z up an arm pointing straight down or up, with Y up an arm in
the sagittal plane with its elbow hinge lateral) a shoulder's Z and Y curves swing fast between
frames; the keyed poses stay exact.

BVH has one frame time and no missing values: it holds every frame number from the first to
the last, and a frame without a pose (``no_data``, null, or absent from poses.json) repeats the
last pose before it (the first pose, before any) — logged as a warning. Lengths are written in
mm by default (``units="m"`` for metres); BVH does not state its unit, so read it back with
``units="mm"`` (Blender's importer: scale 0.001, and Up Z unless exported with ``up="y"``).
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import numpy as np

from armtrack.tracker.exports.upper import UPRIGHT_THORAX, UpperPoses, format_value, length_scale

__all__ = ["BVH_EULER", "BVH_JOINTS", "bvh_rest_pose", "write_bvh"]

log = logging.getLogger(__name__)

#: The rotation channels' order of every joint (intrinsic, scipy upper-case).
BVH_EULER = "ZXY"
#: The joints in file order (parse_bvh adds ``<joint>_End`` after each wrist).
BVH_JOINTS = (
    "Thorax",
    "RightShoulder",
    "RightElbow",
    "RightWrist",
    "LeftShoulder",
    "LeftElbow",
    "LeftWrist",
)


def bvh_rest_pose(sizes: object, up: str = "z") -> tuple[np.ndarray, np.ndarray]:
    """The T-pose of the module docstring, posed by
    :func:`armtrack.tracker.fitting.upper_kinematics.forward_upper_body` with ``sizes``.

    Returns:
        ``(points (2, 4, 3), frames (2, 3, 3, 3))``: per side (right, left) the shoulder, elbow,
        wrist and hand tip in mm from IJ, and the upper-arm, forearm and hand frames, in the
        world axes of ``up`` with the thorax at :data:`~armtrack.tracker.exports.upper.UPRIGHT_THORAX`.
    """
    import torch

    from armtrack.limits.rotations import compose_swing_twist
    from armtrack.tracker.fitting.upper_kinematics import UpperBodyParams, forward_upper_body

    q = compose_swing_twist(torch.tensor(90.0), torch.tensor(0.0), torch.tensor(0.0))
    z = torch.zeros(3, dtype=torch.float64)
    rest = UpperBodyParams(
        z,
        z,
        q.expand(2, 4),
        torch.zeros(2, dtype=torch.float64),
        torch.zeros(2, dtype=torch.float64),
    )
    with torch.no_grad():
        p = forward_upper_body(rest, sizes)  # type: ignore[arg-type]
    tip = p.wrist_mm + float(sizes.hand_length_mm) * p.R_world_hand[..., :, 0]  # type: ignore[attr-defined]
    pts = torch.stack((p.shoulder_mm, p.elbow_mm, p.wrist_mm, tip), dim=-2).numpy()
    rots = torch.stack((p.R_world_upper, p.R_world_fore, p.R_world_hand), dim=-3).numpy()
    R0 = UPRIGHT_THORAX[up]
    return pts @ R0.T, R0 @ rots


def _fill(poses: UpperPoses) -> np.ndarray:
    """For every frame number from the first to the last, the row of poses to show."""
    first, last = int(poses.frames[0]), int(poses.frames[-1])
    src = np.full(last - first + 1, -1, dtype=np.int64)
    src[poses.frames - first] = np.where(poses.has_pose, np.arange(len(poses.frames)), -1)
    held = np.maximum.accumulate(src)  # the last row with a pose at or before each frame
    held[held < 0] = int(np.argmax(poses.has_pose))  # before any pose: the first one
    return held


def _euler(R: np.ndarray) -> np.ndarray:
    """Rotations ``(N, 3, 3)`` → ``(N, 3)`` degrees in :data:`BVH_EULER`, unwrapped along N."""
    from scipy.spatial.transform import Rotation

    with warnings.catch_warnings():  # gimbal lock: scipy still returns an exact decomposition
        warnings.simplefilter("ignore", UserWarning)
        a = Rotation.from_matrix(R).as_euler(BVH_EULER, degrees=True)
    return np.unwrap(a, period=360.0, axis=0)


def write_bvh(poses: UpperPoses, path: str | Path, *, units: str = "mm") -> Path:
    """Write ``poses`` as a BVH file (module docstring), atomically.

    Args:
        poses: from :func:`armtrack.tracker.exports.upper.read_upper_poses`.
        path: the ``.bvh`` to write (its folder is created).
        units: ``"mm"`` or ``"m"`` for the offsets and the root's position.

    Returns:
        ``path``.
    """
    from armtrack.fileio import atomic_write

    scale, dec = length_scale(units)
    path = Path(path)
    rows = _fill(poses)
    missing = len(rows) - int(poses.has_pose.sum())
    if missing:
        log.warning(
            "%s: %d of %d frames have no pose; BVH has no missing values, so they repeat the "
            "last pose before them",
            path,
            missing,
            len(rows),
        )
    rest_pts, rest_rots = bvh_rest_pose(poses.sizes, poses.up)
    has = poses.has_pose
    J_thorax = poses.R_world_thorax[has] @ UPRIGHT_THORAX[poses.up].T  # the world's axes at rest
    angles = [_euler(J_thorax)]
    for side in range(2):
        parent = J_thorax
        segments = (poses.R_world_upper, poses.R_world_fore, poses.R_world_hand)
        for k, seg in enumerate(segments):
            J = seg[has, side] @ rest_rots[side, k].T
            angles.append(_euler(np.swapaxes(parent, -1, -2) @ J))
            parent = J
    pick = np.searchsorted(np.flatnonzero(has), rows)  # frame → row among the posed ones
    position = (poses.thorax_mm[has] * scale)[pick]
    rotation = np.concatenate(angles, axis=1)[pick]

    def v3(x: np.ndarray) -> str:
        return " ".join(format_value(float(c), dec) for c in x * scale)

    rot = " ".join(f"{a}rotation" for a in BVH_EULER)
    lines = [
        "HIERARCHY",
        "ROOT Thorax",
        "{",
        f"\tOFFSET {v3(np.zeros(3))}",
        f"\tCHANNELS 6 Xposition Yposition Zposition {rot}",
    ]
    for side, name in enumerate(("Right", "Left")):
        p = rest_pts[side]
        offsets = (p[0], p[1] - p[0], p[2] - p[1], p[3] - p[2])
        for depth, joint in enumerate(("Shoulder", "Elbow", "Wrist")):
            tab = "\t" * (depth + 1)
            lines += [
                f"{tab}JOINT {name}{joint}",
                tab + "{",
                f"{tab}\tOFFSET {v3(offsets[depth])}",
                f"{tab}\tCHANNELS 3 {rot}",
            ]
        tab = "\t" * 4
        lines += [f"{tab}End Site", tab + "{", f"{tab}\tOFFSET {v3(offsets[3])}", tab + "}"]
        lines += ["\t" * d + "}" for d in (3, 2, 1)]
    lines += ["}", "MOTION", f"Frames: {len(rows)}", f"Frame Time: {1.0 / poses.fps:.8f}"]
    with atomic_write(path) as f:
        f.write("\n".join(lines) + "\n")
        for pos, ang in zip(position, rotation, strict=True):
            vals = [format_value(float(v), dec) for v in pos]
            vals += [format_value(float(v), 6) for v in ang]
            f.write(" ".join(vals) + "\n")
    return path
