"""Forward kinematics of the arm: one implementation, shared by the renderer and the tracker.

The kinematic tree is written once, as a ``parents`` array over :data:`JOINTS`::

    thorax (root, placed by T_world_thorax)
      └─ shoulder  offset body.shoulder_offset_mm in the thorax frame; rotation = shoulder rotation
           └─ elbow   offset (upper_arm.length_mm, 0, 0) in the upper-arm frame; hinge Ry(β)
                └─ wrist  offset (forearm.length_mm, 0, 0) in the forearm frame; no rotation

Conventions (those of :mod:`armtrack.limits.frames`): the shoulder rotation ``R`` (or quaternion
``(w, x, y, z)``, real part first) is the upper-arm frame expressed in the ISB thorax frame
(X forward, Y up, Z right) exactly as :func:`armtrack.limits.frames_from_markers` returns it: columns
``a1`` along the upper arm, ``a2`` the elbow hinge axis, ``a3 = a1 × a2``. The elbow turns the
forearm by ``β`` about the upper arm's local ``+y``: ``R_fore = R_upper · Ry(β)``, so the forearm
points along ``R_upper · (cos β, 0, −sin β)``. Any real ``β`` is allowed, negative flexion (the
elbow bent backwards) included; ``(R · Rx(π), −β)`` puts the elbow and the wrist on the same
points as ``(R, β)`` (the "inverted arm", only the hinge axis and the hand's facing differ).

All functions take any leading batch dimensions ``...`` (broadcast between arguments), follow the
dtype (float32 or float64) and device of ``shoulder_q``, and are differentiable. Lengths are mm.

Example:
    >>> import math
    >>> from armtrack.tracker.fitting.body import ArmBody
    >>> from armtrack.limits.frames import REST_ROTATION
    >>> pose = forward_kinematics_matrix(REST_ROTATION, torch.tensor(math.pi / 2), ArmBody())
    >>> (pose.wrist_mm - pose.elbow_mm).round().tolist()  # forearm forward (+X), 260 mm
    [260.0, 0.0, 0.0]
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from armtrack.checks import as_float_tensor, check_last_dims
from armtrack.limits.rotations import quaternion_to_matrix
from armtrack.tracker.fitting.body import ArmBody

__all__ = [
    "JOINTS",
    "PARENTS",
    "ArmPose",
    "elbow_rotation",
    "forward_kinematics",
    "forward_kinematics_matrix",
    "joint_offsets_mm",
]

#: Joint names, root first.
JOINTS = ("thorax", "shoulder", "elbow", "wrist")
#: Parent of each joint in :data:`JOINTS` (−1: the root).
PARENTS = (-1, 0, 1, 2)


@dataclass(frozen=True)
class ArmPose:
    """A posed arm in world coordinates (mm); every field has the batch dims ``...``.

    Attributes:
        T_world_thorax: ``(..., 4, 4)`` thorax frame (origin IJ) in the world, mm.
        shoulder_mm: ``(..., 3)`` glenohumeral centre.
        elbow_mm: ``(..., 3)`` elbow centre.
        wrist_mm: ``(..., 3)`` wrist centre.
        hand_mm: ``(..., 3)`` centre of the hand ellipsoid.
        R_world_upper: ``(..., 3, 3)`` upper-arm frame (columns a1 along the arm, a2 hinge, a3).
        R_world_fore: ``(..., 3, 3)`` forearm frame (column 0 along the forearm, 1 the hinge).
    """

    T_world_thorax: torch.Tensor
    shoulder_mm: torch.Tensor
    elbow_mm: torch.Tensor
    wrist_mm: torch.Tensor
    hand_mm: torch.Tensor
    R_world_upper: torch.Tensor
    R_world_fore: torch.Tensor

    @property
    def batch_shape(self) -> torch.Size:
        return self.shoulder_mm.shape[:-1]

    @property
    def joints_mm(self) -> torch.Tensor:
        """``(..., 4, 3)`` positions of :data:`JOINTS` (thorax origin IJ, shoulder, elbow, wrist)."""
        ij = self.T_world_thorax[..., :3, 3].expand_as(self.shoulder_mm)
        return torch.stack((ij, self.shoulder_mm, self.elbow_mm, self.wrist_mm), dim=-2)

    @property
    def R_world_thorax(self) -> torch.Tensor:
        """``(..., 3, 3)`` thorax axes in the world (columns X forward, Y up, Z right)."""
        return self.T_world_thorax[..., :3, :3]

    def __getitem__(self, index: object) -> ArmPose:
        """Index the batch dimensions, e.g. ``pose[0]`` or ``pose[:, 2]`` (no ``...`` in ``index``)."""
        if index is Ellipsis or (isinstance(index, tuple) and Ellipsis in index):
            raise IndexError(
                "ArmPose: index the batch dims without '...', e.g. pose[0] or pose[:, 2]"
            )
        return ArmPose(**{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(self)})

    def detach(self) -> ArmPose:
        """The same pose with every tensor detached from the autograd graph."""
        return ArmPose(**{f.name: getattr(self, f.name).detach() for f in dataclasses.fields(self)})


def joint_offsets_mm(
    body: ArmBody, *, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> torch.Tensor:
    """``(4, 3)`` offset of each joint of :data:`JOINTS` in its parent's frame, mm (root: zero)."""
    return torch.tensor(
        [
            [0.0, 0.0, 0.0],
            list(body.shoulder_offset_mm),
            [body.upper_arm.length_mm, 0.0, 0.0],
            [body.forearm.length_mm, 0.0, 0.0],
        ],
        dtype=dtype,
        device=device,
    )


def elbow_rotation(elbow_flexion_rad: torch.Tensor) -> torch.Tensor:
    """The hinge ``Ry(β)`` ``(..., 3, 3)`` taking the upper-arm frame to the forearm frame.

    ``Ry(β) · (1, 0, 0) = (cos β, 0, −sin β)``: flexion is a positive rotation about the hinge.
    """
    b = as_float_tensor(elbow_flexion_rad, "elbow_flexion_rad")
    c, s = torch.cos(b), torch.sin(b)
    z, o = torch.zeros_like(b), torch.ones_like(b)
    return torch.stack((c, z, s, z, o, z, -s, z, c), dim=-1).reshape(*b.shape, 3, 3)


def forward_kinematics(
    shoulder_q: torch.Tensor,
    elbow_flexion_rad: torch.Tensor | float,
    body: ArmBody,
    T_world_thorax: torch.Tensor | None = None,
    *,
    offsets_mm: torch.Tensor | None = None,
) -> ArmPose:
    """Pose the arm from a shoulder quaternion and an elbow flexion.

    Args:
        shoulder_q: ``(..., 4)`` shoulder rotation (w, x, y, z) in the ISB thorax frame; it is
            normalised here (so an optimiser may move it freely off the unit sphere); ``q`` and
            ``−q`` give the same pose.
        elbow_flexion_rad: ``(...)`` elbow flexion β in radians, any sign (negative: bent
            backwards).
        body: segment lengths and the shoulder's offset.
        T_world_thorax: ``(..., 4, 4)`` thorax frame in the world (mm); default the identity.
        offsets_mm: ``(..., 4, 3)`` to override :func:`joint_offsets_mm` (e.g. to fit lengths).

    Returns:
        :class:`ArmPose` with the broadcast batch dims of the inputs.

    Raises:
        TypeError: non-floating inputs.
        ValueError: wrong trailing shapes, or batch dims that do not broadcast.
    """
    q = as_float_tensor(shoulder_q, "shoulder_q")
    check_last_dims(q, "shoulder_q", (4,), "shoulder quaternions (w, x, y, z)")
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return forward_kinematics_matrix(
        quaternion_to_matrix(q), elbow_flexion_rad, body, T_world_thorax, offsets_mm=offsets_mm
    )


def forward_kinematics_matrix(
    R_thorax_upper: torch.Tensor,
    elbow_flexion_rad: torch.Tensor | float,
    body: ArmBody,
    T_world_thorax: torch.Tensor | None = None,
    *,
    offsets_mm: torch.Tensor | None = None,
) -> ArmPose:
    """:func:`forward_kinematics` with the shoulder rotation given as ``(..., 3, 3)`` matrices.

    ``R_thorax_upper`` is used as given (not re-orthonormalised).
    """
    R_sh = as_float_tensor(R_thorax_upper, "R_thorax_upper")
    check_last_dims(R_sh, "R_thorax_upper", (3, 3), "shoulder rotation matrices")
    dtype, device = R_sh.dtype, R_sh.device
    beta = torch.as_tensor(elbow_flexion_rad, dtype=dtype, device=device)
    if not beta.dtype.is_floating_point:
        raise TypeError(f"elbow_flexion_rad: expected floating point radians, got {beta.dtype}")
    if T_world_thorax is None:
        T = torch.eye(4, dtype=dtype, device=device)
    else:
        T = as_float_tensor(T_world_thorax, "T_world_thorax").to(dtype=dtype, device=device)
        check_last_dims(T, "T_world_thorax", (4, 4), "homogeneous thorax poses in mm")
    if offsets_mm is None:
        off = joint_offsets_mm(body, dtype=dtype, device=device)
    else:
        off = as_float_tensor(offsets_mm, "offsets_mm").to(dtype=dtype, device=device)
        check_last_dims(off, "offsets_mm", (len(JOINTS), 3), "joint offsets in mm")
    try:
        batch = torch.broadcast_shapes(R_sh.shape[:-2], beta.shape, T.shape[:-2], off.shape[:-2])
    except RuntimeError:
        raise ValueError(
            f"batch dims do not broadcast: shoulder {tuple(R_sh.shape[:-2])}, elbow "
            f"{tuple(beta.shape)}, T_world_thorax {tuple(T.shape[:-2])}, offsets {tuple(off.shape[:-2])}"
        ) from None

    eye = torch.eye(3, dtype=dtype, device=device)
    local_R = (T[..., :3, :3], R_sh, elbow_rotation(beta), eye)
    pos: list[torch.Tensor] = []
    rot: list[torch.Tensor] = []
    for j, parent in enumerate(PARENTS):
        if parent < 0:
            pos.append(T[..., :3, 3])
            rot.append(local_R[j])
        else:
            pos.append(pos[parent] + (rot[parent] @ off[..., j, :, None])[..., 0])
            rot.append(rot[parent] @ local_R[j])

    def b(x: torch.Tensor, event: int) -> torch.Tensor:
        return x.expand(*batch, *x.shape[x.ndim - event :])

    hand = pos[3] + body.hand.offset_mm * rot[3][..., :, 0]
    return ArmPose(
        T_world_thorax=b(T, 2),
        shoulder_mm=b(pos[1], 1),
        elbow_mm=b(pos[2], 1),
        wrist_mm=b(pos[3], 1),
        hand_mm=b(hand, 1),
        R_world_upper=b(rot[1], 2),
        R_world_fore=b(rot[2], 2),
    )
