"""The rendered upper body: sizes (mm), pose per frame, keyframed poses, and forward kinematics.

This is the body that synthetic upper-body scenes draw (:mod:`armtrack.tracker.synthetic.soft_body`
blends its parts into one surface); the tracker's own model only approximates it.

Conventions (those of :mod:`armtrack.limits.frames` and :mod:`armtrack.tracker.fitting.body`):

* **Thorax frame** — ISB: origin IJ, **X forward**, **Y up**, **Z right**, mm. ``T_world_thorax``
  (4×4, rigid, mm) places it in the world.
* **Right arm** — the shoulder rotation ``q`` (w, x, y, z) is the upper-arm frame in the thorax
  frame (columns ``a1`` along the upper arm, ``a2`` the elbow hinge, ``a3 = a1 × a2``); the elbow
  turns the forearm by ``β`` about ``+y`` (``R_fore = R_upper · Ry(β)``); the hand frame is
  ``R_hand = R_fore · Rx(−p)`` for the pronation ``p`` (0 neutral: with the arm hanging and the
  forearm forward the palm faces the body and the thumb is up; positive turns the palm down).
* **Left arm** — given in the right-arm convention, as :func:`armtrack.limits.frames_from_markers`
  returns it for ``side="left"``: the arm is posed as a right arm with the same numbers, then every
  point is mirrored across the thorax's sagittal plane by :func:`armtrack.limits.frames.mirror_markers`
  (thorax Z negated). The left shoulder centre is the mirror of ``shoulder_offset_mm``.

Keyframed poses (the motions of :mod:`armtrack.tracker.synthetic.upper_scene` files): the thorax by
IJ's world position, yaw, lean and side lean, ``R_world_thorax = Rz(yaw) · R0 · Rz(−lean) · Rx(side)``;
each arm by :class:`armtrack.tracker.synthetic.motion.Keyframe` plus ``pronation_deg``, all
interpolated with the same eased parameter per segment.

Example:
    >>> body = UpperBodySizes()
    >>> pose = UpperBodyPose.rest(1)
    >>> j = forward_kinematics(pose, body)
    >>> (j.right.elbow_mm - j.right.shoulder_mm).round().tolist()  # hanging: straight down (thorax −Y)
    [[0.0, -300.0, 0.0]]
    >>> float(j.left.shoulder_mm[0, 2]), float(j.right.shoulder_mm[0, 2])
    (-180.0, 180.0)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass

from armtrack.config import STRICT_FINITE, load_config
from armtrack.limits.frames import REST_ROTATION, mirror_markers
from armtrack.limits.rotations import matrix_to_quaternion, quaternion_to_matrix
from armtrack.tracker.synthetic.motion import Easing, Keyframe, MotionConfig, ease, sample_motion
from armtrack.tracker.synthetic.scene import R_WORLD_THORAX_0

__all__ = [
    "ARM_SIDES",
    "ArmJoints",
    "ArmKeyframe",
    "ArmMotion",
    "HandSize",
    "HeadSize",
    "LimbSize",
    "ThoraxKeyframe",
    "ThoraxMotion",
    "TorsoSize",
    "UpperBodyJoints",
    "UpperBodyPose",
    "UpperBodySizes",
    "forward_kinematics",
    "load_upper_body",
    "sample_arm",
    "thorax_transforms",
]

ARM_SIDES = ("right", "left")

Mm = Annotated[float, Field(gt=0.0)]
Vec3 = tuple[float, float, float]
Size3 = tuple[Mm, Mm, Mm]


@dataclass(config=STRICT_FINITE)
class LimbSize:
    """A tapered limb segment: a round cone from its proximal joint to its distal joint."""

    length_mm: Mm
    """Joint-centre to joint-centre length, mm."""
    proximal_radius_mm: Mm
    """Radius at the proximal joint centre, mm."""
    distal_radius_mm: Mm
    """Radius at the distal joint centre, mm."""


@dataclass(config=STRICT_FINITE)
class HandSize:
    """A flat hand (an ellipsoid in the hand frame) with a thumb (a round cone)."""

    offset_mm: Mm = 80.0
    """Wrist → hand centre along the hand frame's +x, mm."""
    semi_axes_mm: Size3 = (85.0, 20.0, 45.0)
    """Semi-axes along the hand frame's x (length), y (thickness, the palm normal) and z (width), mm."""
    thumb_base_mm: Vec3 = (-40.0, 0.0, -30.0)
    """Thumb base in the hand frame relative to the hand centre, mm (−z is the thumb side)."""
    thumb_tip_mm: Vec3 = (10.0, 0.0, -58.0)
    """Thumb tip in the hand frame relative to the hand centre, mm."""
    thumb_radius_mm: Mm = 11.0
    """Thumb radius, mm."""


@dataclass(config=STRICT_FINITE)
class TorsoSize:
    """The trunk: a chest ellipsoid, an abdomen/pelvis ellipsoid and a shoulder-girdle capsule,
    blended (axis-aligned with the thorax frame; centres in the thorax frame, mm from IJ)."""

    chest_centre_mm: Vec3 = (-60.0, -150.0, 0.0)
    """Centre of the chest ellipsoid, mm."""
    chest_semi_axes_mm: Size3 = (110.0, 170.0, 150.0)
    """Chest semi-axes along X (depth), Y (height), Z (half width), mm."""
    abdomen_centre_mm: Vec3 = (-55.0, -420.0, 0.0)
    """Centre of the abdomen/pelvis ellipsoid, mm."""
    abdomen_semi_axes_mm: Size3 = (100.0, 190.0, 135.0)
    """Abdomen semi-axes along X, Y, Z, mm."""
    girdle_centre_mm: Vec3 = (-45.0, -45.0, 0.0)
    """Centre of the shoulder-girdle capsule, whose axis runs along thorax Z, mm."""
    girdle_half_length_mm: Mm = 135.0
    """Half length of the girdle's axis, mm."""
    girdle_radius_mm: Mm = 50.0
    """Girdle radius, mm (its ends round off the shoulders)."""


@dataclass(config=STRICT_FINITE)
class HeadSize:
    """Neck (a round cone going up) and head (an ellipsoid); both drawn as torso."""

    neck_base_mm: Vec3 = (-35.0, -20.0, 0.0)
    """Bottom of the neck's axis in the thorax frame, mm."""
    neck_top_mm: Vec3 = (-20.0, 110.0, 0.0)
    """Top of the neck's axis in the thorax frame, mm."""
    neck_radius_mm: Mm = 50.0
    """Neck radius, mm."""
    head_centre_mm: Vec3 = (-5.0, 225.0, 0.0)
    """Head centre in the thorax frame, mm."""
    head_semi_axes_mm: Size3 = (100.0, 118.0, 80.0)
    """Head semi-axes along X (depth), Y (height), Z (half width), mm."""


@dataclass(config=STRICT_FINITE)
class UpperBodySizes:
    """Sizes of the rendered upper body, an adult's by default (all lengths mm). Both arms have
    the same sizes; the left side is the mirror image of the right."""

    shoulder_offset_mm: Vec3 = (-40.0, -50.0, 180.0)
    """Right glenohumeral centre in the thorax frame, mm from IJ (the left one: Z negated)."""
    upper_arm: LimbSize = Field(
        default_factory=lambda: LimbSize(
            length_mm=300.0, proximal_radius_mm=50.0, distal_radius_mm=38.0
        )
    )
    """Shoulder → elbow round cone."""
    forearm: LimbSize = Field(
        default_factory=lambda: LimbSize(
            length_mm=260.0, proximal_radius_mm=40.0, distal_radius_mm=26.0
        )
    )
    """Elbow → wrist round cone."""
    hand: HandSize = Field(default_factory=HandSize)
    """The flat hand beyond the wrist."""
    torso: TorsoSize = Field(default_factory=TorsoSize)
    """The trunk."""
    head: HeadSize = Field(default_factory=HeadSize)
    """Neck and head."""
    texture_seed: int = 0
    """Base seed of the parts' surface textures (each part adds its part id)."""


def load_upper_body(source: str | Path | dict | None = None) -> UpperBodySizes:
    """Load :class:`UpperBodySizes` from a YAML file or mapping (``None``: the defaults).

    Raises:
        armtrack.config.ConfigError: unreadable YAML, unknown keys, non-positive sizes.
    """
    return load_config(UpperBodySizes, source)


@dataclasses.dataclass(frozen=True)
class UpperBodyPose:
    """The pose of ``F`` frames (float64 numpy arrays).

    Attributes:
        T_world_thorax: ``(F, 4, 4)`` rigid thorax → world, mm.
        shoulder_q: ``{"right", "left"}`` → ``(F, 4)`` unit quaternions (w, x, y, z), ISB thorax
            frame, right-arm convention (the left arm mirrored as :mod:`armtrack.limits.frames` does).
        elbow_flexion_deg: side → ``(F,)``.
        pronation_deg: side → ``(F,)`` (0 neutral, positive palm down).
    """

    T_world_thorax: np.ndarray
    shoulder_q: dict[str, np.ndarray]
    elbow_flexion_deg: dict[str, np.ndarray]
    pronation_deg: dict[str, np.ndarray]

    @property
    def n_frames(self) -> int:
        return int(self.T_world_thorax.shape[0])

    def __getitem__(self, index: object) -> UpperBodyPose:
        """Frames ``index`` (an int keeps a frame axis of length 1)."""
        ix = [index] if isinstance(index, int) else index
        return UpperBodyPose(
            self.T_world_thorax[ix],
            {s: v[ix] for s, v in self.shoulder_q.items()},
            {s: v[ix] for s, v in self.elbow_flexion_deg.items()},
            {s: v[ix] for s, v in self.pronation_deg.items()},
        )

    @staticmethod
    def rest(n_frames: int = 1) -> UpperBodyPose:
        """Arms hanging, elbows at 90° (forearms forward), pronation 0, thorax at the world origin."""
        q = matrix_to_quaternion(REST_ROTATION).numpy()
        T = np.broadcast_to(np.eye(4), (n_frames, 4, 4)).copy()
        return UpperBodyPose(
            T,
            {s: np.tile(q, (n_frames, 1)) for s in ARM_SIDES},
            {s: np.full(n_frames, 90.0) for s in ARM_SIDES},
            {s: np.zeros(n_frames) for s in ARM_SIDES},
        )


@dataclasses.dataclass(frozen=True)
class ArmJoints:
    """One arm's joint centres and segment frames in the world, ``(F, 3)`` mm / ``(F, 3, 3)``.

    The frames are proper rotations (for the left arm, the mirror ``M R M`` of the right-arm
    convention frame, ``M`` = diag(1, 1, −1) in the thorax frame), so textures can be glued to them.
    ``thumb_base_mm`` / ``thumb_tip_mm`` are the ends of the thumb's axis.
    """

    shoulder_mm: np.ndarray
    elbow_mm: np.ndarray
    wrist_mm: np.ndarray
    hand_mm: np.ndarray
    thumb_base_mm: np.ndarray
    thumb_tip_mm: np.ndarray
    R_world_upper: np.ndarray
    R_world_fore: np.ndarray
    R_world_hand: np.ndarray


@dataclasses.dataclass(frozen=True)
class UpperBodyJoints:
    """Forward kinematics of both arms: ``right``, ``left`` and the thorax transform ``(F, 4, 4)``."""

    T_world_thorax: np.ndarray
    right: ArmJoints
    left: ArmJoints

    def arm(self, side: str) -> ArmJoints:
        return self.right if side == "right" else self.left


def _rx(deg: np.ndarray) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s, z, o = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack((o, z, z, z, c, -s, z, s, c), -1).reshape(*a.shape, 3, 3)


def _ry(deg: np.ndarray) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s, z, o = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack((c, z, s, z, o, z, -s, z, c), -1).reshape(*a.shape, 3, 3)


def _arm_in_thorax(
    q: np.ndarray, flex_deg: np.ndarray, pron_deg: np.ndarray, body: UpperBodySizes
) -> tuple[dict[str, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """A right-convention arm in the thorax frame: points ``(F, 3)`` and frames ``(F, 3, 3)``."""
    qt = torch.tensor(np.asarray(q, dtype=np.float64))
    R_up = quaternion_to_matrix(qt / torch.linalg.vector_norm(qt, dim=-1, keepdim=True)).numpy()
    R_fo = R_up @ _ry(np.asarray(flex_deg, dtype=np.float64))
    R_ha = R_fo @ _rx(-np.asarray(pron_deg, dtype=np.float64))
    h = body.hand
    sh = np.tile(np.asarray(body.shoulder_offset_mm, dtype=np.float64), (len(R_up), 1))
    el = sh + R_up[..., :, 0] * body.upper_arm.length_mm
    wr = el + R_fo[..., :, 0] * body.forearm.length_mm
    ha = wr + R_ha[..., :, 0] * h.offset_mm
    pts = {
        "shoulder": sh,
        "elbow": el,
        "wrist": wr,
        "hand": ha,
        "thumb_base": ha + R_ha @ np.asarray(h.thumb_base_mm),
        "thumb_tip": ha + R_ha @ np.asarray(h.thumb_tip_mm),
    }
    return pts, (R_up, R_fo, R_ha)


def forward_kinematics(pose: UpperBodyPose, body: UpperBodySizes) -> UpperBodyJoints:
    """Joint centres and segment frames of both arms in world mm (float64).

    The left arm's numbers are in the right-arm convention: it is posed as a right arm and its
    points mirrored with :func:`armtrack.limits.frames.mirror_markers` (thorax Z negated).
    """
    T = np.asarray(pose.T_world_thorax, dtype=np.float64)
    R_wt, t_wt = T[:, :3, :3], T[:, :3, 3]
    M = np.diag([1.0, 1.0, -1.0])
    arms = {}
    for side in ARM_SIDES:
        pts, frames = _arm_in_thorax(
            pose.shoulder_q[side], pose.elbow_flexion_deg[side], pose.pronation_deg[side], body
        )
        if side == "left":
            pts = {k: v.numpy() for k, v in mirror_markers(pts, lateral_axis=2).items()}
            frames = tuple(M @ R @ M for R in frames)
        world = {k: np.einsum("fij,fj->fi", R_wt, v) + t_wt for k, v in pts.items()}
        arms[side] = ArmJoints(
            shoulder_mm=world["shoulder"],
            elbow_mm=world["elbow"],
            wrist_mm=world["wrist"],
            hand_mm=world["hand"],
            thumb_base_mm=world["thumb_base"],
            thumb_tip_mm=world["thumb_tip"],
            R_world_upper=R_wt @ frames[0],
            R_world_fore=R_wt @ frames[1],
            R_world_hand=R_wt @ frames[2],
        )
    return UpperBodyJoints(T, arms["right"], arms["left"])


# ---- keyframed poses (the scene files' motions) ------------------------------------------------
def _when(frame: float | None, time_s: float | None) -> None:
    if (frame is None) == (time_s is None):
        raise ValueError("give exactly one of 'frame' and 'time_s'")
    if (frame is not None and frame < 0) or (time_s is not None and time_s < 0):
        raise ValueError("'frame' / 'time_s' must be ≥ 0")


@dataclass(config=STRICT_FINITE)
class ThoraxKeyframe:
    """One keyframe of the trunk: where IJ is and how the thorax is turned."""

    frame: int | float | None = None
    """Frame index (may be fractional); give this or ``time_s``."""
    time_s: float | None = None
    """Time in seconds from the first frame; or ``frame``."""
    position_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """World position of the thorax origin (IJ, top of the sternum), mm."""
    yaw_deg: float = 0.0
    """Turn about the world vertical, degrees; 0 faces +Y, positive counter-clockwise from above."""
    lean_deg: float = 0.0
    """Forward lean of the thorax (about its Z axis), degrees; negative leans back."""
    side_lean_deg: float = 0.0
    """Sideways lean toward the subject's right (about the thorax X axis), degrees."""

    @model_validator(mode="after")
    def _check(self) -> ThoraxKeyframe:
        _when(self.frame, self.time_s)
        return self

    def frame_index(self, fps: float) -> float:
        """The keyframe's (fractional) frame index."""
        return float(self.frame) if self.frame is not None else float(self.time_s) * fps  # type: ignore[arg-type]


@dataclass(config=STRICT_FINITE)
class ThoraxMotion:
    """Keyframed trunk motion."""

    keyframes: list[ThoraxKeyframe] = Field(
        default_factory=lambda: [ThoraxKeyframe(frame=0, position_mm=(0.0, 0.0, 50.0))]
    )
    """Keyframes in increasing time order; at least one."""
    easing: Easing = "smoothstep"
    """``"smoothstep"`` or ``"linear"`` (see :func:`armtrack.tracker.synthetic.motion.ease`)."""


@dataclass(config=STRICT_FINITE)
class ArmKeyframe(Keyframe):
    """An arm keyframe: :class:`armtrack.tracker.synthetic.motion.Keyframe` plus the pronation."""

    pronation_deg: float = 0.0
    """Forearm pronation–supination, degrees (0 neutral: palm toward the body; positive palm down)."""

    def plain(self) -> Keyframe:
        """The keyframe without the pronation (what :func:`sample_motion` takes)."""
        d = {f: getattr(self, f) for f in Keyframe.__dataclass_fields__}
        return Keyframe(**d)


def _arm_default() -> list[ArmKeyframe]:
    return [ArmKeyframe(frame=0, elevation_deg=10.0, plane_deg=60.0, elbow_flexion_deg=60.0)]


@dataclass(config=STRICT_FINITE)
class ArmMotion:
    """Keyframed motion of one arm (shoulder, elbow, pronation)."""

    keyframes: list[ArmKeyframe] = Field(default_factory=_arm_default)
    """Keyframes in increasing time order; at least one."""
    easing: Easing = "smoothstep"
    """``"smoothstep"`` or ``"linear"``."""


def _segments(kt: np.ndarray, f: np.ndarray, easing: str) -> tuple[np.ndarray, np.ndarray]:
    """Segment index and eased parameter of frames ``f`` between keyframe times ``kt``."""
    if len(kt) == 1:
        return np.zeros(len(f), dtype=int), np.zeros(len(f))
    seg = np.clip(np.searchsorted(kt, f, side="right") - 1, 0, len(kt) - 2)
    u = torch.as_tensor((f - kt[seg]) / (kt[seg + 1] - kt[seg]))
    return seg, ease(u, easing).numpy()  # type: ignore[arg-type]


def _lerp(values: np.ndarray, seg: np.ndarray, s: np.ndarray) -> np.ndarray:
    if len(values) == 1:
        return np.repeat(values[:1], len(seg), axis=0)
    s = s.reshape(-1, *([1] * (values.ndim - 1)))
    return values[seg] + s * (values[seg + 1] - values[seg])


def _rot(axis: int, deg: np.ndarray) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((len(a), 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[:, axis, axis] = 1.0
    R[:, i, i], R[:, i, j], R[:, j, i], R[:, j, j] = c, -s, s, c
    return R


def thorax_transforms(motion: ThoraxMotion, frames: Sequence[int], fps: float) -> np.ndarray:
    """``T_world_thorax`` ``(F, 4, 4)`` of the keyframed trunk at integer ``frames``."""
    keys = motion.keyframes
    kt = np.array([k.frame_index(fps) for k in keys])
    seg, s = _segments(kt, np.asarray(frames, dtype=np.float64), motion.easing)
    v = np.array([[*k.position_mm, k.yaw_deg, k.lean_deg, k.side_lean_deg] for k in keys])
    x = _lerp(v, seg, s)
    T = np.tile(np.eye(4), (len(x), 1, 1))
    T[:, :3, :3] = _rot(2, x[:, 3]) @ R_WORLD_THORAX_0 @ _rot(2, -x[:, 4]) @ _rot(0, x[:, 5])
    T[:, :3, 3] = x[:, :3]
    return T


def sample_arm(
    motion: ArmMotion, frames: Sequence[int], fps: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(shoulder_q (F, 4), elbow_flexion_deg (F,), pronation_deg (F,))`` at integer ``frames``;
    quaternion signs continuous along ``frames``."""
    m = sample_motion(
        MotionConfig(keyframes=[k.plain() for k in motion.keyframes], easing=motion.easing),
        list(frames),
        fps,
    )
    kt = np.array([k.frame_index(fps) for k in motion.keyframes])
    seg, s = _segments(kt, np.asarray(frames, dtype=np.float64), motion.easing)
    pron = _lerp(np.array([k.pronation_deg for k in motion.keyframes]), seg, s)
    return m.shoulder_q.numpy(), m.elbow_flexion_deg.numpy(), pron
