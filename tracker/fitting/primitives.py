"""The renderer's primitives of a posed body: capsules, ellipsoids and a sphere in world mm.

Above both :mod:`armtrack.tracker.fitting.body` (the sizes) and
:mod:`armtrack.tracker.fitting.kinematics` (the pose); the synthetic scenes draw these shapes.
Part ids are those of :data:`armtrack.tracker.fitting.body.PART_IDS`.
"""

from __future__ import annotations

import numpy as np

from armtrack.tracker.fitting.body import (
    PART_FOREARM,
    PART_HAND,
    PART_TORSO,
    PART_UPPER_ARM,
    ArmBody,
)
from armtrack.tracker.fitting.kinematics import ArmPose
from armtrack.tracker.synthetic.render import Primitive

__all__ = ["body_primitives"]


def _frame(rotation: np.ndarray, origin: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = origin
    return t


def body_primitives(pose: ArmPose, body: ArmBody) -> list[Primitive]:
    """The renderer's primitives for one posed body.

    Args:
        pose: an unbatched :class:`armtrack.tracker.fitting.kinematics.ArmPose` (every field without batch dims).
        body: the sizes the pose was computed with.

    Returns:
        :class:`armtrack.tracker.synthetic.render.Primitive` s in world mm: the torso ellipsoid, shoulder-girdle
        capsule, neck capsule and head sphere (part 1; neck and head when ``body.head`` is set), the upper-arm capsule (2), the forearm
        capsule (3) and the hand ellipsoid (4). Capsules run along their local ``+x`` from the
        origin, with ``size = (radius, length)``.

    Raises:
        ValueError: the pose is batched.
    """
    if tuple(pose.shoulder_mm.shape) != (3,):
        raise ValueError(
            f"pose: expected an unbatched ArmPose (shoulder_mm of shape (3,)), got shape "
            f"{tuple(pose.shoulder_mm.shape)}; pick one element first, e.g. pose[i]"
        )

    def a(t: object) -> np.ndarray:
        return np.asarray(t.detach().cpu().numpy() if hasattr(t, "detach") else t, dtype=np.float64)

    T_wt = a(pose.T_world_thorax)
    R_wt = T_wt[:3, :3]

    def in_world(p_thorax: tuple[float, float, float]) -> np.ndarray:
        return T_wt[:3, :3] @ np.asarray(p_thorax, dtype=np.float64) + T_wt[:3, 3]

    seed = body.texture_seed
    R_up, R_fore = a(pose.R_world_upper), a(pose.R_world_fore)
    prims = [
        Primitive(
            name="torso",
            part_id=PART_TORSO,
            kind="ellipsoid",
            T_world_prim=_frame(R_wt, in_world(body.torso.centre_mm)),
            size=tuple(float(s) for s in body.torso.semi_axes_mm),
            texture_seed=seed + PART_TORSO,
        )
    ]
    # The girdle's local +x is the thorax's +Z: columns (Z, X, Y) keep a right-handed frame.
    R_girdle = R_wt @ np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    g0 = np.asarray(body.torso.girdle_centre_mm) - [0.0, 0.0, body.torso.girdle_half_length_mm]
    prims.append(
        Primitive(
            name="shoulder_girdle",
            part_id=PART_TORSO,
            kind="capsule",
            T_world_prim=_frame(R_girdle, in_world(tuple(g0))),
            size=(
                float(body.torso.girdle_radius_mm),
                2.0 * float(body.torso.girdle_half_length_mm),
            ),
            texture_seed=seed + 30 + PART_TORSO,
        )
    )
    if body.head is not None:
        # The neck's local +x is the thorax's +Y: columns (Y, -X, Z) keep a right-handed frame.
        R_neck = R_wt @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        prims += [
            Primitive(
                name="neck",
                part_id=PART_TORSO,
                kind="capsule",
                T_world_prim=_frame(R_neck, in_world(body.head.neck_base_mm)),
                size=(float(body.head.neck_radius_mm), float(body.head.neck_length_mm)),
                texture_seed=seed + 10 + PART_TORSO,
            ),
            Primitive(
                name="head",
                part_id=PART_TORSO,
                kind="sphere",
                T_world_prim=_frame(R_wt, in_world(body.head.head_centre_mm)),
                size=(float(body.head.head_radius_mm),),
                texture_seed=seed + 20 + PART_TORSO,
            ),
        ]
    hand_centre = a(pose.hand_mm)
    prims += [
        Primitive(
            name="upper_arm",
            part_id=PART_UPPER_ARM,
            kind="capsule",
            T_world_prim=_frame(R_up, a(pose.shoulder_mm)),
            size=(float(body.upper_arm.radius_mm), float(body.upper_arm.length_mm)),
            texture_seed=seed + PART_UPPER_ARM,
        ),
        Primitive(
            name="forearm",
            part_id=PART_FOREARM,
            kind="capsule",
            T_world_prim=_frame(R_fore, a(pose.elbow_mm)),
            size=(float(body.forearm.radius_mm), float(body.forearm.length_mm)),
            texture_seed=seed + PART_FOREARM,
        ),
        Primitive(
            name="hand",
            part_id=PART_HAND,
            kind="ellipsoid",
            T_world_prim=_frame(R_fore, hand_centre),
            size=tuple(float(s) for s in body.hand.semi_axes_mm),
            texture_seed=seed + PART_HAND,
        ),
    ]
    return prims
