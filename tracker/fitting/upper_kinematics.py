"""Forward kinematics of the upper body: a thorax pose and two arms, batched and differentiable.

Parameters per frame (:class:`UpperBodyParams`, 16 DOF): the thorax pose (rotation vector, rad,
and translation of IJ, mm, in the world: ``T_world_thorax``), and per arm, stacked along a side
dimension ``(..., 2)`` in the order of :data:`SIDES` (right, left):

* the shoulder rotation, a unit quaternion ``(w, x, y, z)`` — the upper-arm frame in the ISB
  thorax frame (X forward, Y up, Z right), in the **right-arm convention** of
  :mod:`armtrack.limits.frames` (columns ``a1`` along the upper arm, ``a2`` the elbow hinge,
  ``a3 = a1 × a2``); a left arm's quaternion is the one :func:`armtrack.limits.frames_from_markers`
  returns for ``side="left"``: the arm mirrored across the thorax's sagittal plane (Z negated,
  :func:`armtrack.limits.frames.mirror_markers`) is posed as a right arm, then mirrored back;
* the elbow flexion ``β`` (rad), the hinge ``Ry(β)`` of :func:`armtrack.tracker.fitting.kinematics.elbow_rotation`;
* the pronation ``π`` (rad) about the forearm's axis: the hand frame is ``R_fore · Rx(−π)``, so
  with the forearm pointing forward from a hanging arm ``π = 0`` is thumb up (palm facing the
  body) and ``π = +90°`` palm down, for either arm (the palm is the hand frame's ``−y`` side).

The head and neck are rigid on the thorax. Every function takes any leading batch dims ``...``
(broadcast between the parameters and the sizes), follows the dtype (float32/float64) and device
of ``params.thorax_rotvec``, and is differentiable in the parameters and the sizes.

For an optimiser, :func:`pack_params` / :func:`unpack_params` map the parameters to a vector
``(..., 16)`` (:data:`PARAM_NAMES`) with each shoulder as a local rotation-vector increment ``δ``
about a reference quaternion, ``q = retract(q_ref, δ)`` as in
:func:`armtrack.tracker.fitting.objective.retract`.

Example:
    >>> from armtrack.tracker.fitting.upper_body import UpperBodySizes
    >>> pose = forward_upper_body(UpperBodyParams.neutral(), UpperBodySizes())
    >>> (pose.wrist_mm - pose.elbow_mm).round().tolist()  # both forearms forward (+X), 260 mm
    [[260.0, 0.0, 0.0], [260.0, 0.0, 0.0]]
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from armtrack.checks import as_float_tensor, check_last_dims
from armtrack.limits.frames import mirror_markers
from armtrack.limits.rotations import (
    REST_ROTATION,
    axis_angle_to_quaternion,
    canonical_quaternion,
    matrix_to_quaternion,
    quaternion_conjugate,
    quaternion_multiply,
    quaternion_to_matrix,
)
from armtrack.tracker.fitting.kinematics import elbow_rotation
from armtrack.tracker.fitting.objective import retract
from armtrack.tracker.fitting.upper_body import UpperBodySizes, as_size_tensor, size_index

__all__ = [
    "ARM_SYMMETRIES",
    "JOINT_NAMES",
    "N_DOF",
    "PARAM_NAMES",
    "SIDES",
    "UpperBodyParams",
    "UpperBodyPose",
    "arm_equivalents",
    "forward_upper_body",
    "frame_twists",
    "mirror_left",
    "pack_params",
    "part_frames",
    "unpack_params",
]

#: The arms, in the order of every side dimension.
SIDES = ("right", "left")
#: The joints of :attr:`UpperBodyPose.joints_mm` (the MPJPE joints), in order.
JOINT_NAMES = (
    "right_shoulder",
    "right_elbow",
    "right_wrist",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
)
#: Entries of the packed parameter vector (:func:`pack_params`).
PARAM_NAMES = (
    "thorax_rx",
    "thorax_ry",
    "thorax_rz",
    "thorax_x_mm",
    "thorax_y_mm",
    "thorax_z_mm",
    *(
        f"{side}_{n}"
        for side in SIDES
        for n in ("shoulder_dx", "shoulder_dy", "shoulder_dz", "elbow", "pronation")
    ),
)
N_DOF = len(PARAM_NAMES)

_I_UPPER = size_index("upper_arm_length_mm")
_I_FORE = size_index("forearm_length_mm")
_I_HAND = size_index("hand_length_mm")
_I_RIGHT = size_index("right_shoulder_mm.x")
_I_LEFT = size_index("left_shoulder_mm.x")


def mirror_left(v: torch.Tensor) -> torch.Tensor:
    """Reflect thorax-frame vectors ``(..., 3)`` across the sagittal plane (Z negated), exactly as
    :func:`armtrack.limits.frames.mirror_markers` reflects a left arm; dtype and device kept."""
    return mirror_markers({"v": v}, lateral_axis=2)["v"].to(v.dtype)


def _mirror_frame(R: torch.Tensor) -> torch.Tensor:
    """A mirrored arm's frame ``(..., 3, 3)``: columns ``a1``, ``a2`` reflected, ``a3 = a1 × a2``
    (a proper rotation, the right-arm construction of :mod:`armtrack.limits.frames`)."""
    a1 = mirror_left(R[..., :, 0])
    a2 = mirror_left(R[..., :, 1])
    return torch.stack((a1, a2, torch.linalg.cross(a1, a2, dim=-1)), dim=-1)


def _rx(angle: torch.Tensor) -> torch.Tensor:
    """Rotations ``(..., 3, 3)`` by ``angle (...)`` radians about ``+x`` (``Rx·(0, 1, 0) =
    (0, cos, sin)``), built directly: the forward kinematics runs inside every fit iteration."""
    c, s = torch.cos(angle), torch.sin(angle)
    z, o = torch.zeros_like(angle), torch.ones_like(angle)
    return torch.stack((o, z, z, z, c, -s, z, s, c), dim=-1).reshape(*angle.shape, 3, 3)


@dataclass(frozen=True)
class UpperBodyParams:
    """The pose parameters of the upper body; fields broadcast over batch dims ``...``.

    Attributes:
        thorax_rotvec: ``(..., 3)`` rotation vector (rad) of ``R_world_thorax``.
        thorax_translation_mm: ``(..., 3)`` IJ in the world, mm.
        shoulder_q: ``(..., 2, 4)`` shoulder rotations (w, x, y, z), right then left, each in the
            right-arm convention (left mirrored); normalised inside, ``q`` and ``−q`` alike.
        elbow_rad: ``(..., 2)`` elbow flexion β, any sign (negative: bent backwards).
        pronation_rad: ``(..., 2)`` forearm pronation (+) / supination (−) from thumb up.

    Raises:
        TypeError, ValueError: non-floating fields or wrong trailing shapes.
    """

    thorax_rotvec: torch.Tensor
    thorax_translation_mm: torch.Tensor
    shoulder_q: torch.Tensor
    elbow_rad: torch.Tensor
    pronation_rad: torch.Tensor

    def __post_init__(self) -> None:
        for name, dims, meaning in (
            ("thorax_rotvec", (3,), "rotation vectors in radians"),
            ("thorax_translation_mm", (3,), "thorax origin IJ in the world, mm"),
            ("shoulder_q", (2, 4), "right and left shoulder quaternions (w, x, y, z)"),
            ("elbow_rad", (2,), "right and left elbow flexion, radians"),
            ("pronation_rad", (2,), "right and left pronation, radians"),
        ):
            t = as_float_tensor(getattr(self, name), name)
            check_last_dims(t, name, dims, meaning)
            object.__setattr__(self, name, t)

    @property
    def batch_shape(self) -> torch.Size:
        """The broadcast batch dims ``...`` of the fields."""
        return torch.broadcast_shapes(
            self.thorax_rotvec.shape[:-1],
            self.thorax_translation_mm.shape[:-1],
            self.shoulder_q.shape[:-2],
            self.elbow_rad.shape[:-1],
            self.pronation_rad.shape[:-1],
        )

    @classmethod
    def neutral(
        cls,
        batch_shape: tuple[int, ...] = (),
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> UpperBodyParams:
        """Thorax at the world origin with the world's axes; both arms hanging, forearms forward
        (``REST_ROTATION``, ``β = 90°``), thumbs up."""
        kw = {"dtype": dtype, "device": device}
        q = matrix_to_quaternion(REST_ROTATION).to(**kw)
        return cls(
            thorax_rotvec=torch.zeros(*batch_shape, 3, **kw),
            thorax_translation_mm=torch.zeros(*batch_shape, 3, **kw),
            shoulder_q=q.expand(*batch_shape, 2, 4).clone(),
            elbow_rad=torch.full((*batch_shape, 2), math.pi / 2, **kw),
            pronation_rad=torch.zeros(*batch_shape, 2, **kw),
        )

    @classmethod
    def stack(cls, params: list[UpperBodyParams]) -> UpperBodyParams:
        """Parameters of one batch shape ``()`` each, stacked into a batch ``(len(params),)``."""
        return cls(
            *(torch.stack([getattr(p, f.name) for p in params]) for f in dataclasses.fields(cls))
        )

    def __getitem__(self, index: object) -> UpperBodyParams:
        """Index the batch dims (fields must already share them; no ``...`` in ``index``)."""
        b = self.batch_shape
        return UpperBodyParams(
            self.thorax_rotvec.expand(*b, 3)[index],
            self.thorax_translation_mm.expand(*b, 3)[index],
            self.shoulder_q.expand(*b, 2, 4)[index],
            self.elbow_rad.expand(*b, 2)[index],
            self.pronation_rad.expand(*b, 2)[index],
        )

    def detach(self) -> UpperBodyParams:
        return UpperBodyParams(
            **{f.name: getattr(self, f.name).detach() for f in dataclasses.fields(self)}
        )


@dataclass(frozen=True)
class UpperBodyPose:
    """A posed upper body in world coordinates (mm); ``2`` is the side dim (:data:`SIDES`).

    Attributes:
        T_world_thorax: ``(..., 4, 4)`` thorax frame (origin IJ; columns X forward, Y up, Z right).
        shoulder_mm: ``(..., 2, 3)`` glenohumeral centres.
        elbow_mm: ``(..., 2, 3)`` elbow centres.
        wrist_mm: ``(..., 2, 3)`` wrist centres.
        hand_mm: ``(..., 2, 3)`` hand slab centres (half a hand length beyond the wrist).
        R_world_upper: ``(..., 2, 3, 3)`` upper-arm frames (``a1`` along the arm, ``a2`` hinge).
        R_world_fore: ``(..., 2, 3, 3)`` forearm frames (column 0 along the forearm, 1 the hinge).
        R_world_hand: ``(..., 2, 3, 3)`` hand frames (x along the hand, y thickness, z width).
        sizes: ``(..., S)`` the size vector the pose was computed with (for the surface).

    The left arm's frames are the physical (mirrored back, proper) rotations.
    """

    T_world_thorax: torch.Tensor
    shoulder_mm: torch.Tensor
    elbow_mm: torch.Tensor
    wrist_mm: torch.Tensor
    hand_mm: torch.Tensor
    R_world_upper: torch.Tensor
    R_world_fore: torch.Tensor
    R_world_hand: torch.Tensor
    sizes: torch.Tensor

    @property
    def batch_shape(self) -> torch.Size:
        return self.T_world_thorax.shape[:-2]

    @property
    def R_world_thorax(self) -> torch.Tensor:
        """``(..., 3, 3)`` thorax axes in the world."""
        return self.T_world_thorax[..., :3, :3]

    @property
    def joints_mm(self) -> torch.Tensor:
        """``(..., 6, 3)`` the joints of :data:`JOINT_NAMES` (shoulder, elbow, wrist; right, left)."""
        j = torch.stack((self.shoulder_mm, self.elbow_mm, self.wrist_mm), dim=-2)  # (..., 2, 3, 3)
        return j.reshape(*j.shape[:-3], 6, 3)

    def __getitem__(self, index: object) -> UpperBodyPose:
        """Index the batch dims, e.g. ``pose[0]`` (no ``...`` in ``index``)."""
        if index is Ellipsis or (isinstance(index, tuple) and Ellipsis in index):
            raise IndexError("UpperBodyPose: index the batch dims without '...', e.g. pose[0]")
        return UpperBodyPose(
            **{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(self)}
        )

    def detach(self) -> UpperBodyPose:
        return UpperBodyPose(
            **{f.name: getattr(self, f.name).detach() for f in dataclasses.fields(self)}
        )


def forward_upper_body(
    params: UpperBodyParams, sizes: UpperBodySizes | torch.Tensor
) -> UpperBodyPose:
    """Pose the upper body.

    Args:
        params: the pose parameters, batch dims ``...``.
        sizes: :class:`armtrack.tracker.fitting.upper_body.UpperBodySizes`, or a size vector
            ``(..., S)`` (differentiable) broadcasting with the parameters.

    Returns:
        :class:`UpperBodyPose` with the broadcast batch dims, in the dtype and on the device of
        ``params.thorax_rotvec``.

    Raises:
        ValueError: batch dims that do not broadcast, or a size vector of the wrong length.
    """
    dtype, device = params.thorax_rotvec.dtype, params.thorax_rotvec.device
    s = as_size_tensor(sizes, dtype=dtype, device=device)
    try:
        batch = torch.broadcast_shapes(params.batch_shape, s.shape[:-1])
    except RuntimeError:
        raise ValueError(
            f"batch dims do not broadcast: parameters {tuple(params.batch_shape)}, sizes "
            f"{tuple(s.shape[:-1])}"
        ) from None
    cv = {"dtype": dtype, "device": device}
    R_wt = quaternion_to_matrix(axis_angle_to_quaternion(params.thorax_rotvec.to(**cv)))
    t_wt = params.thorax_translation_mm.to(**cv)
    q = params.shoulder_q.to(**cv)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    beta, pron = params.elbow_rad.to(**cv), params.pronation_rad.to(**cv)

    # Both arms as right arms in the thorax frame (the left one in its mirrored space).
    right = s[..., _I_RIGHT : _I_RIGHT + 3]
    left = mirror_left(s[..., _I_LEFT : _I_LEFT + 3])
    shoulder = torch.stack(torch.broadcast_tensors(right, left), dim=-2)  # (..., 2, 3)
    l_up, l_fore, l_hand = (s[..., i, None, None] for i in (_I_UPPER, _I_FORE, _I_HAND))
    R_up = quaternion_to_matrix(q)
    R_fore = R_up @ elbow_rotation(beta)
    R_hand = R_fore @ _rx(-pron)
    elbow = shoulder + l_up * R_up[..., :, 0]
    wrist = elbow + l_fore * R_fore[..., :, 0]
    hand = wrist + 0.5 * l_hand * R_hand[..., :, 0]

    pts = torch.stack(torch.broadcast_tensors(shoulder, elbow, wrist, hand), dim=-2)  # (..,2,4,3)
    rots = torch.stack(torch.broadcast_tensors(R_up, R_fore, R_hand), dim=-3)  # (..., 2, 3, 3, 3)
    pts = torch.cat((pts[..., :1, :, :], mirror_left(pts[..., 1:, :, :])), dim=-3)
    rots = torch.cat((rots[..., :1, :, :, :], _mirror_frame(rots[..., 1:, :, :, :])), dim=-4)
    Rw = R_wt[..., None, None, :, :]
    pts_w = (Rw @ pts[..., None])[..., 0] + t_wt[..., None, None, :]
    rots_w = Rw @ rots

    R_b, t_b = torch.broadcast_tensors(R_wt, t_wt[..., None, :].expand(*t_wt.shape[:-1], 3, 3))
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], **cv).expand(*R_b.shape[:-2], 1, 4)
    T = torch.cat((torch.cat((R_b, t_b[..., :1, :].transpose(-1, -2)), -1), bottom), -2)
    pts_w = pts_w.expand(*batch, 2, 4, 3)
    rots_w = rots_w.expand(*batch, 2, 3, 3, 3)
    return UpperBodyPose(
        T_world_thorax=T.expand(*batch, 4, 4),
        shoulder_mm=pts_w[..., 0, :],
        elbow_mm=pts_w[..., 1, :],
        wrist_mm=pts_w[..., 2, :],
        hand_mm=pts_w[..., 3, :],
        R_world_upper=rots_w[..., 0, :, :],
        R_world_fore=rots_w[..., 1, :, :],
        R_world_hand=rots_w[..., 2, :, :],
        sizes=s.expand(*batch, s.shape[-1]),
    )


def part_frames(pose: UpperBodyPose) -> tuple[torch.Tensor, torch.Tensor]:
    """The seven rigid frames the body's parts ride on (the surface's ``PART_FRAME``):
    rotations ``(..., 7, 3, 3)`` and origins ``(..., 7, 3)`` world mm — thorax at IJ, then the
    right and the left upper arm at the shoulder, forearm at the elbow, hand at the hand's
    centre. Each part's surface, and its samples, move rigidly with its frame when the pose
    parameters change (the sizes held): what the fit's Jacobians use."""
    R = torch.stack(
        (
            pose.R_world_thorax,
            pose.R_world_upper[..., 0, :, :],
            pose.R_world_fore[..., 0, :, :],
            pose.R_world_hand[..., 0, :, :],
            pose.R_world_upper[..., 1, :, :],
            pose.R_world_fore[..., 1, :, :],
            pose.R_world_hand[..., 1, :, :],
        ),
        dim=-3,
    )
    o = torch.stack(
        (
            pose.T_world_thorax[..., :3, 3],
            pose.shoulder_mm[..., 0, :],
            pose.elbow_mm[..., 0, :],
            pose.hand_mm[..., 0, :],
            pose.shoulder_mm[..., 1, :],
            pose.elbow_mm[..., 1, :],
            pose.hand_mm[..., 1, :],
        ),
        dim=-2,
    )
    return R, o


def _skew(v: torch.Tensor) -> torch.Tensor:
    """The cross-product matrices ``[v]× (..., 3, 3)`` of ``v (..., 3)``."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack((z, -w, y, w, z, -x, -y, x, z), -1).reshape(*v.shape, 3)


def _left_jacobian(rv: torch.Tensor) -> torch.Tensor:
    """SO(3)'s left Jacobian ``(..., 3, 3)`` at rotation vectors ``rv (..., 3)``: column ``k`` is
    the world angular velocity of ``exp(rv)`` per unit of ``rv_k`` (series below 1e-4 rad)."""
    th2 = (rv * rv).sum(-1)[..., None, None]
    th = torch.sqrt(th2)
    small = th < 1e-4
    safe = torch.where(small, torch.ones_like(th), th)
    a = torch.where(small, 0.5 - th2 / 24.0, (1.0 - torch.cos(safe)) / (safe * safe))
    b = torch.where(small, 1.0 / 6.0 - th2 / 120.0, (safe - torch.sin(safe)) / safe**3)
    K = _skew(rv)
    eye = torch.eye(3, dtype=rv.dtype, device=rv.device)
    return eye + a * K + b * (K @ K)


def frame_twists(
    params: UpperBodyParams, pose: UpperBodyPose, increments: torch.Tensor | None = None
) -> torch.Tensor:
    """How the body's seven rigid frames move per packed parameter (:data:`PARAM_NAMES`), in
    closed form; ``increments (..., 2, 3)`` are the shoulders' ``δ`` of the packed vector
    (default ``0``, the fit's linearisation point: ``q = retract(q_ref, δ)``).

    Frames in the order of :func:`part_frames`: thorax,
    then right and left upper arm, forearm, hand. Returns ``(..., 16, 7, 6)``: rows ``(ω, ȯ)``,
    the frame's world angular velocity (rad per unit of the parameter) and its origin's velocity
    (IJ, shoulder, elbow, hand centre; mm per unit). The thorax's rotation vector acts through
    SO(3)'s left Jacobian; a shoulder increment turns its arm about the shoulder along the upper
    arm's own axes, the elbow about its hinge ``a2``, the pronation the hand about the forearm's
    axis. A left arm's angular velocities are its right-arm convention's mirrored (a reflection
    negates an axial vector): ``−`` the world frame's columns, but ``+`` for the lateral ``a3``.
    ``pose`` is :func:`forward_upper_body` at ``params``.
    """
    T = pose.T_world_thorax
    dtype, device = T.dtype, T.device
    t = T[..., :3, 3]
    origins = part_frames(pose)[1]  # (..., 7, 3)
    batch = origins.shape[:-2]
    omega = torch.zeros(*batch, N_DOF, 7, 3, dtype=dtype, device=device)
    pivot = torch.zeros(*batch, N_DOF, 7, 3, dtype=dtype, device=device)
    jl = _left_jacobian(params.thorax_rotvec.to(dtype).expand(*batch, 3))
    omega[..., 0:3, :, :] = jl.transpose(-1, -2)[..., :, None, :]
    pivot[..., 0:3, :, :] = t[..., None, None, :]
    sign_axes = torch.tensor([[1.0, 1.0, 1.0], [-1.0, -1.0, 1.0]], dtype=dtype, device=device)
    for side in range(2):
        up, fore = pose.R_world_upper[..., side, :, :], pose.R_world_fore[..., side, :, :]
        sgn = 1.0 if side == 0 else -1.0
        k0, f = 6 + 5 * side, 1 + 3 * side  # first parameter, upper-arm frame
        arm = slice(f, f + 3)
        # shoulder increments: the upper arm's own axes (columns), mirrored for the left arm;
        # away from δ = 0 the body rates of q_ref ⊗ (1, δ/2)/|·| are (I − [δ/2]×) / (1 + |δ/2|²)
        if increments is None:
            cols = (up * sign_axes[side]).transpose(-1, -2)  # (..., 3 params, 3)
        else:
            h = 0.5 * increments[..., side, :].to(dtype).expand(*batch, 3)
            W = (torch.eye(3, dtype=dtype, device=device) - _skew(h)) / (1.0 + (h * h).sum(-1))[
                ..., None, None
            ]
            cols = ((up * sign_axes[side]) @ W).transpose(-1, -2)
        omega[..., k0 : k0 + 3, arm, :] = cols[..., :, None, :]
        pivot[..., k0 : k0 + 3, arm, :] = pose.shoulder_mm[..., side, None, None, :]
        omega[..., k0 + 3, f + 1 : f + 3, :] = sgn * up[..., None, :, 1]  # elbow hinge a2
        pivot[..., k0 + 3, f + 1 : f + 3, :] = pose.elbow_mm[..., side, None, :]
        omega[..., k0 + 4, f + 2, :] = -sgn * fore[..., :, 0]  # pronation: about the forearm
        pivot[..., k0 + 4, f + 2, :] = pose.wrist_mm[..., side, :]
    o_dot = torch.linalg.cross(omega, origins[..., None, :, :] - pivot, dim=-1)
    o_dot[..., 3:6, :, :] = torch.eye(3, dtype=dtype, device=device)[:, None, :]
    return torch.cat((omega, o_dot), -1)


#: The arm's exact symmetries (:func:`arm_equivalents`), in order.
ARM_SYMMETRIES = ("identity", "hand", "mirror", "mirror_hand")


def _wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angles (rad) wrapped into ``(−π, π]``."""
    return torch.atan2(torch.sin(a), torch.cos(a))


def arm_equivalents(params: UpperBodyParams) -> UpperBodyParams:
    """The arm parameters that pose the model's surface identically, batch ``(4, ...)`` in the
    order of :data:`ARM_SYMMETRIES` (applied to both arms alike; mix arms by indexing).

    The upper arm and forearm are round and the hand slab is symmetric under a half turn about
    its long axis, so per arm: ``hand`` is ``π + 180°`` (the slab turned over); ``mirror`` is the
    upper arm turned half about its own axis with the elbow bent the other way,
    ``(q·Rx(180°), −β, π + 180°)``, which leaves the forearm and the hand frames unchanged
    (``Rx(π)·Ry(−β) = Ry(β)·Rx(π)``); ``mirror_hand`` is both. No data term can tell them apart;
    only the priors can (the half-turned shoulder of the seed paper's Figure 4 is ``mirror``
    of a valid pose). Pronations are wrapped into ``(−180°, 180°]``; the rest is unchanged.
    """
    b = params.batch_shape
    q = params.shoulder_q.expand(*b, 2, 4)
    beta = params.elbow_rad.expand(*b, 2)
    pron = params.pronation_rad.expand(*b, 2)
    half = torch.zeros_like(q)
    half[..., 1] = 1.0  # Rx(180°) as (w, x, y, z)
    q_m = quaternion_multiply(q, half)
    flip = _wrap_angle(pron + math.pi)
    rep = (4, *(1,) * len(b))
    return UpperBodyParams(
        params.thorax_rotvec.expand(*b, 3)[None].repeat(*rep, 1),
        params.thorax_translation_mm.expand(*b, 3)[None].repeat(*rep, 1),
        torch.stack((q, q, q_m, q_m)),
        torch.stack((beta, beta, -beta, -beta)),
        torch.stack((_wrap_angle(pron), flip, flip, _wrap_angle(pron))),
    )


def pack_params(params: UpperBodyParams, reference_q: torch.Tensor) -> torch.Tensor:
    """The parameters as a vector ``(..., 16)`` in :data:`PARAM_NAMES` order.

    Each shoulder enters as ``δ`` (rad, upper-arm frame) with ``q = retract(q_ref, δ)``: the
    exact inverse of :func:`unpack_params` for rotations within 180° of the reference (``δ``
    grows without bound as the relative angle nears 180°, so keep the reference near the pose).

    Args:
        params: the parameters, batch dims ``...``.
        reference_q: ``(..., 2, 4)`` reference shoulder quaternions (w, x, y, z), right then left.
    """
    ref = as_float_tensor(reference_q, "reference_q")
    check_last_dims(ref, "reference_q", (2, 4), "reference shoulder quaternions (w, x, y, z)")
    b = torch.broadcast_shapes(params.batch_shape, ref.shape[:-2])
    q = params.shoulder_q / torch.linalg.vector_norm(params.shoulder_q, dim=-1, keepdim=True)
    rel = canonical_quaternion(quaternion_multiply(quaternion_conjugate(ref.to(q)), q))
    delta = 2.0 * rel[..., 1:] / rel[..., :1]
    arms = torch.cat((delta, params.elbow_rad[..., None], params.pronation_rad[..., None]), -1)
    return torch.cat(
        (
            params.thorax_rotvec.expand(*b, 3),
            params.thorax_translation_mm.to(params.thorax_rotvec).expand(*b, 3),
            arms.to(params.thorax_rotvec).expand(*b, 2, 5).reshape(*b, 10),
        ),
        dim=-1,
    )


def unpack_params(x: torch.Tensor, reference_q: torch.Tensor) -> UpperBodyParams:
    """:class:`UpperBodyParams` from a vector ``(..., 16)`` (:func:`pack_params`), differentiable.

    Args:
        x: ``(..., 16)`` in :data:`PARAM_NAMES` order.
        reference_q: ``(..., 2, 4)`` the reference shoulder quaternions (w, x, y, z).
    """
    x = as_float_tensor(x, "x")
    check_last_dims(x, "x", (N_DOF,), "packed upper-body parameters (PARAM_NAMES)")
    ref = as_float_tensor(reference_q, "reference_q").to(x)
    check_last_dims(ref, "reference_q", (2, 4), "reference shoulder quaternions (w, x, y, z)")
    arms = x[..., 6:].reshape(*x.shape[:-1], 2, 5)
    return UpperBodyParams(
        thorax_rotvec=x[..., 0:3],
        thorax_translation_mm=x[..., 3:6],
        shoulder_q=retract(ref, arms[..., :3]),
        elbow_rad=arms[..., 3],
        pronation_rad=arms[..., 4],
    )
