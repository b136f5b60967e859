"""A compiled forward kinematics for the fit's hot path: packed parameters → the posed body and
its primitives, in one pass.

:func:`fast_pose` returns what ``forward_upper_body(unpack_params(x, ref), sizes)`` and
:func:`~armtrack.tracker.fitting.upper_surface.part_shapes` return, for a batch of packed
vectors ``x (B, 16)`` about reference shoulders ``ref (B, 2, 4)``, without autograd. The
Levenberg–Marquardt fit (:mod:`armtrack.tracker.fitting.upper_objective`) poses the body a few
times per iteration; the torch version of these few dozen products of 3×3 matrices spends its
time dispatching small operations, which this kernel does not. The reference stays
:func:`~armtrack.tracker.fitting.upper_kinematics.forward_upper_body` (differentiable: the size
calibration and the forward-mode Jacobian use it); ``tests/tracker/test_upper_fast.py`` pins
this kernel to it. CPU and float64 only (:func:`fast_pose_applies`).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
import torch.autograd.forward_ad as fwAD

from armtrack.tracker.fitting.upper_body import size_index
from armtrack.tracker.fitting.upper_kinematics import N_DOF, UpperBodyParams, UpperBodyPose
from armtrack.tracker.fitting.upper_surface import PartShapes

__all__ = ["fast_pose", "fast_pose_applies", "fast_rigid_rows", "fast_twists"]

#: Size-vector entries the kernel reads, in the order of its ``idx`` argument.
_NAMES = (
    "torso_centre_mm.x",
    "torso_semi_axes_mm.x",
    "girdle_centre_mm.x",
    "girdle_half_length_mm",
    "girdle_radius_mm",
    "neck_base_mm.x",
    "neck_length_mm",
    "neck_radius_mm",
    "head_centre_mm.x",
    "head_radius_mm",
    "right_shoulder_mm.x",
    "left_shoulder_mm.x",
    "upper_arm_length_mm",
    "upper_arm_radius_mm",
    "forearm_length_mm",
    "forearm_radius_mm",
    "hand_length_mm",
    "hand_width_mm",
    "hand_thickness_mm",
)
_IDX = np.array([size_index(n) for n in _NAMES], dtype=np.int64)


@numba.njit(cache=True)
def _quat_matrix(w: float, x: float, y: float, z: float, R: np.ndarray) -> None:
    """The rotation matrix of the unit quaternion ``(w, x, y, z)`` into ``R (3, 3)``."""
    R[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[0, 1] = 2.0 * (x * y - w * z)
    R[0, 2] = 2.0 * (x * z + w * y)
    R[1, 0] = 2.0 * (x * y + w * z)
    R[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[1, 2] = 2.0 * (y * z - w * x)
    R[2, 0] = 2.0 * (x * z - w * y)
    R[2, 1] = 2.0 * (y * z + w * x)
    R[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@numba.njit(cache=True)
def _kernel(x, ref, s, idx, T, joints, rots, q_out, cap_a, cap_b, torso_c):  # type: ignore[no-untyped-def]
    """Fill the outputs for each of ``B`` packed vectors (shapes: :func:`fast_pose`)."""
    B = x.shape[0]
    Rt = np.empty((3, 3))
    Ra = np.empty((3, 3))
    Rf = np.empty((3, 3))
    Rh = np.empty((3, 3))
    loc = np.empty((4, 3))  # shoulder, elbow, wrist, hand in the thorax frame
    for b in range(B):
        # thorax: exp of the rotation vector, by its quaternion (as the reference)
        rx, ry, rz = x[b, 0], x[b, 1], x[b, 2]
        th = math.sqrt(rx * rx + ry * ry + rz * rz)
        if th < 1e-8:
            k = 0.5 - th * th / 48.0
        else:
            k = math.sin(0.5 * th) / th
        _quat_matrix(math.cos(0.5 * th), k * rx, k * ry, k * rz, Rt)
        t0, t1, t2 = x[b, 3], x[b, 4], x[b, 5]
        for i in range(3):
            for j in range(3):
                T[b, i, j] = Rt[i, j]
            T[b, 3, i] = 0.0
        T[b, 0, 3], T[b, 1, 3], T[b, 2, 3], T[b, 3, 3] = t0, t1, t2, 1.0
        for side in range(2):
            o = 6 + 5 * side
            # q = ref ⊗ (1, δ/2), normalised
            aw, ax, ay, az = ref[b, side, 0], ref[b, side, 1], ref[b, side, 2], ref[b, side, 3]
            dx, dy, dz = 0.5 * x[b, o], 0.5 * x[b, o + 1], 0.5 * x[b, o + 2]
            qw = aw - ax * dx - ay * dy - az * dz
            qx = ax + aw * dx + ay * dz - az * dy
            qy = ay + aw * dy - ax * dz + az * dx
            qz = az + aw * dz + ax * dy - ay * dx
            n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
            q_out[b, side, 0], q_out[b, side, 1] = qw, qx
            q_out[b, side, 2], q_out[b, side, 3] = qy, qz
            _quat_matrix(qw, qx, qy, qz, Ra)
            cb, sb = math.cos(x[b, o + 3]), math.sin(x[b, o + 3])
            cp, sp = math.cos(x[b, o + 4]), math.sin(x[b, o + 4])
            for i in range(3):  # R_fore = R_up Ry(β); R_hand = R_fore Rx(−π)
                Rf[i, 0] = Ra[i, 0] * cb - Ra[i, 2] * sb
                Rf[i, 1] = Ra[i, 1]
                Rf[i, 2] = Ra[i, 0] * sb + Ra[i, 2] * cb
            for i in range(3):
                Rh[i, 0] = Rf[i, 0]
                Rh[i, 1] = Rf[i, 1] * cp - Rf[i, 2] * sp
                Rh[i, 2] = Rf[i, 1] * sp + Rf[i, 2] * cp
            base = idx[10] if side == 0 else idx[11]
            loc[0, 0], loc[0, 1], loc[0, 2] = s[base], s[base + 1], s[base + 2]
            if side == 1:
                loc[0, 2] = -loc[0, 2]  # the left offset, posed in the mirrored space
            for i in range(3):
                loc[1, i] = loc[0, i] + s[idx[12]] * Ra[i, 0]
                loc[2, i] = loc[1, i] + s[idx[14]] * Rf[i, 0]
                loc[3, i] = loc[2, i] + 0.5 * s[idx[16]] * Rh[i, 0]
            if side == 1:  # mirrored back: points reflected, frames (a1, a2) reflected, a3 = a1×a2
                for j in range(4):
                    loc[j, 2] = -loc[j, 2]
                for M in (Ra, Rf, Rh):
                    M[2, 0] = -M[2, 0]
                    M[2, 1] = -M[2, 1]
                    M[0, 2] = M[1, 0] * M[2, 1] - M[2, 0] * M[1, 1]
                    M[1, 2] = M[2, 0] * M[0, 1] - M[0, 0] * M[2, 1]
                    M[2, 2] = M[0, 0] * M[1, 1] - M[1, 0] * M[0, 1]
            for j in range(4):
                for i in range(3):
                    joints[b, side, j, i] = (
                        Rt[i, 0] * loc[j, 0] + Rt[i, 1] * loc[j, 1] + Rt[i, 2] * loc[j, 2]
                    ) + x[b, 3 + i]
            for m, M in enumerate((Ra, Rf, Rh)):
                for i in range(3):
                    for j in range(3):
                        rots[b, side, m, i, j] = (
                            Rt[i, 0] * M[0, j] + Rt[i, 1] * M[1, j] + Rt[i, 2] * M[2, j]
                        )
        # the torso's primitives: thorax-frame points (X, Y, Z) to the world
        gx, gy, gh = s[idx[2]], s[idx[2] + 1], s[idx[3]]
        nx, ny, nl = s[idx[5]], s[idx[5] + 1], s[idx[6]]
        hx, hy = s[idx[8]], s[idx[8] + 1]
        ends = (
            (gx, gy, -gh, gx, gy, gh),
            (nx, ny, 0.0, nx, ny + nl, 0.0),
            (hx, hy, 0.0, hx, hy, 0.0),
        )
        for c in range(3):
            e = ends[c]
            for i in range(3):
                cap_a[b, c, i] = Rt[i, 0] * e[0] + Rt[i, 1] * e[1] + Rt[i, 2] * e[2] + x[b, 3 + i]
                cap_b[b, c, i] = Rt[i, 0] * e[3] + Rt[i, 1] * e[4] + Rt[i, 2] * e[5] + x[b, 3 + i]
        cx, cy = s[idx[0]], s[idx[0] + 1]
        for i in range(3):
            torso_c[b, i] = Rt[i, 0] * cx + Rt[i, 1] * cy + x[b, 3 + i]
            for side in range(2):
                cap_a[b, 3 + 2 * side, i] = joints[b, side, 0, i]
                cap_b[b, 3 + 2 * side, i] = joints[b, side, 1, i]
                cap_a[b, 4 + 2 * side, i] = joints[b, side, 1, i]
                cap_b[b, 4 + 2 * side, i] = joints[b, side, 2, i]


@numba.njit(cache=True)
def _twists_kernel(x, T, joints, rots, out):  # type: ignore[no-untyped-def]
    """:func:`~armtrack.tracker.fitting.upper_kinematics.frame_twists` of ``B`` packed vectors
    posed as ``T (B, 4, 4)``, ``joints (B, 2, 4, 3)``, ``rots (B, 2, 3, 3, 3)`` into
    ``out (B, 16, 7, 6)`` (zeroed here)."""
    B = x.shape[0]
    om = np.zeros((16, 7, 3))
    pv = np.zeros((16, 7, 3))
    org = np.empty((7, 3))
    K = np.empty((3, 3))
    for b in range(B):
        om[:] = 0.0
        pv[:] = 0.0
        for i in range(3):
            org[0, i] = T[b, i, 3]
            for side in range(2):
                org[1 + 3 * side, i] = joints[b, side, 0, i]
                org[2 + 3 * side, i] = joints[b, side, 1, i]
                org[3 + 3 * side, i] = joints[b, side, 3, i]
        # the thorax's rotation vector: SO(3)'s left Jacobian, I + a K + b K², K = [r]×
        rx, ry, rz = x[b, 0], x[b, 1], x[b, 2]
        th2 = rx * rx + ry * ry + rz * rz
        th = math.sqrt(th2)
        if th < 1e-4:
            a, c = 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
        else:
            a, c = (1.0 - math.cos(th)) / th2, (th - math.sin(th)) / (th2 * th)
        K[0, 0], K[0, 1], K[0, 2] = 0.0, -rz, ry
        K[1, 0], K[1, 1], K[1, 2] = rz, 0.0, -rx
        K[2, 0], K[2, 1], K[2, 2] = -ry, rx, 0.0
        for i in range(3):
            for k in range(3):
                kk = 0.0
                for m in range(3):
                    kk += K[i, m] * K[m, k]
                v = (1.0 if i == k else 0.0) + a * K[i, k] + c * kk
                for f in range(7):
                    om[k, f, i] = v
                    pv[k, f, i] = org[0, i]
        for side in range(2):
            sgn = 1.0 if side == 0 else -1.0
            k0, f = 6 + 5 * side, 1 + 3 * side
            hx, hy, hz = 0.5 * x[b, k0], 0.5 * x[b, k0 + 1], 0.5 * x[b, k0 + 2]
            n = 1.0 + hx * hx + hy * hy + hz * hz
            # W = (I − [h]×) / n: body rates of q_ref ⊗ (1, h) / |·| per unit of δ
            W00, W01, W02 = 1.0 / n, hz / n, -hy / n
            W10, W11, W12 = -hz / n, 1.0 / n, hx / n
            W20, W21, W22 = hy / n, -hx / n, 1.0 / n
            for i in range(3):
                u0 = rots[b, side, 0, i, 0]
                u1 = rots[b, side, 0, i, 1]
                u2 = rots[b, side, 0, i, 2]  # mirrored: a1, a2 negated, the lateral a3 not
                u0, u1 = u0 * sgn, u1 * sgn
                w0 = u0 * W00 + u1 * W10 + u2 * W20
                w1 = u0 * W01 + u1 * W11 + u2 * W21
                w2 = u0 * W02 + u1 * W12 + u2 * W22
                for g in range(f, f + 3):
                    om[k0, g, i], om[k0 + 1, g, i], om[k0 + 2, g, i] = w0, w1, w2
                    pv[k0, g, i] = joints[b, side, 0, i]
                    pv[k0 + 1, g, i] = joints[b, side, 0, i]
                    pv[k0 + 2, g, i] = joints[b, side, 0, i]
                e = sgn * rots[b, side, 0, i, 1]  # the elbow's hinge a2
                for g in range(f + 1, f + 3):
                    om[k0 + 3, g, i] = e
                    pv[k0 + 3, g, i] = joints[b, side, 1, i]
                om[k0 + 4, f + 2, i] = -sgn * rots[b, side, 1, i, 0]  # about the forearm
                pv[k0 + 4, f + 2, i] = joints[b, side, 2, i]
        for k in range(16):
            for g in range(7):
                w0, w1, w2 = om[k, g, 0], om[k, g, 1], om[k, g, 2]
                d0 = org[g, 0] - pv[k, g, 0]
                d1 = org[g, 1] - pv[k, g, 1]
                d2 = org[g, 2] - pv[k, g, 2]
                out[b, k, g, 0], out[b, k, g, 1], out[b, k, g, 2] = w0, w1, w2
                if 3 <= k < 6:
                    out[b, k, g, 3] = 1.0 if k == 3 else 0.0
                    out[b, k, g, 4] = 1.0 if k == 4 else 0.0
                    out[b, k, g, 5] = 1.0 if k == 5 else 0.0
                else:
                    out[b, k, g, 3] = w1 * d2 - w2 * d1
                    out[b, k, g, 4] = w2 * d0 - w0 * d2
                    out[b, k, g, 5] = w0 * d1 - w1 * d0


def fast_twists(x: torch.Tensor, pose: UpperBodyPose) -> torch.Tensor:
    """:func:`~armtrack.tracker.fitting.upper_kinematics.frame_twists` ``(B, 16, 7, 6)`` of
    packed vectors ``x (B, 16)`` (their shoulder increments included) and the body posed at
    them, by a compiled kernel (float64, CPU; pinned to the reference by the tests)."""
    xn = np.ascontiguousarray(x.detach().numpy().reshape(-1, N_DOF))
    B = xn.shape[0]
    joints = torch.stack((pose.shoulder_mm, pose.elbow_mm, pose.wrist_mm, pose.hand_mm), -2)
    rots = torch.stack((pose.R_world_upper, pose.R_world_fore, pose.R_world_hand), -3)
    out = np.empty((B, N_DOF, 7, 6))
    _twists_kernel(
        xn,
        np.ascontiguousarray(pose.T_world_thorax.detach().expand(B, 4, 4).numpy()),
        np.ascontiguousarray(joints.detach().expand(B, 2, 4, 3).numpy()),
        np.ascontiguousarray(rots.detach().expand(B, 2, 3, 3, 3).numpy()),
        out,
    )
    return torch.from_numpy(out)


@numba.njit(cache=True)
def _rows_kernel(
    p: np.ndarray,
    g: np.ndarray,
    frame: np.ndarray,
    origin: np.ndarray,
    twists: np.ndarray,
    out: np.ndarray,
) -> None:
    """``out[b, k, i] = twists[b, k, f] · ((p − o_f) × g, g)`` with ``f = frame[b, i]``; ``p``
    ``(B or 1, n, 3)``."""
    B, n = frame.shape
    shared = p.shape[0] == 1
    for b in range(B):
        pb = 0 if shared else b
        for i in range(n):
            f = frame[b, i]
            dx = p[pb, i, 0] - origin[b, f, 0]
            dy = p[pb, i, 1] - origin[b, f, 1]
            dz = p[pb, i, 2] - origin[b, f, 2]
            g0, g1, g2 = g[b, i, 0], g[b, i, 1], g[b, i, 2]
            l0 = dy * g2 - dz * g1
            l1 = dz * g0 - dx * g2
            l2 = dx * g1 - dy * g0
            for k in range(N_DOF):
                t = twists[b, k, f]
                out[b, k, i] = t[0] * l0 + t[1] * l1 + t[2] * l2 + t[3] * g0 + t[4] * g1 + t[5] * g2


def fast_rigid_rows(
    p: torch.Tensor,
    g: torch.Tensor,
    frame: torch.Tensor,
    origin: torch.Tensor,
    twists: torch.Tensor,
) -> torch.Tensor:
    """The rigid-motion Jacobian rows ``(B, 16, n)``: per point ``p`` (``(n, 3)`` shared by the
    batch, or ``(B, n, 3)``) with spatial gradient ``g (B, n, 3)`` riding on frame ``frame
    (B, n)`` (origins ``origin (B, 7, 3)``, twists ``(B, 16, 7, 6)`` of
    :func:`fast_twists`), ``twist · ((p − o) × g, g)``; a compiled kernel (float64, CPU; the
    objective's torch expression is its reference, pinned by the tests)."""
    B, n = frame.shape
    pn = p.detach().reshape(-1, n, 3).numpy()
    out = np.empty((B, N_DOF, n))
    _rows_kernel(
        np.ascontiguousarray(pn),
        np.ascontiguousarray(g.detach().numpy()),
        np.ascontiguousarray(frame.numpy()),
        np.ascontiguousarray(origin.detach().numpy()),
        np.ascontiguousarray(twists.detach().numpy()),
        out,
    )
    return torch.from_numpy(out)


def fast_pose_applies(x: torch.Tensor, sizes: torch.Tensor) -> bool:
    """Whether :func:`fast_pose` serves these inputs: CPU float64, one size vector ``(S,)``, no
    derivative wanted (neither autograd nor a forward-mode dual)."""
    if x.device.type != "cpu" or x.dtype != torch.float64 or sizes.dtype != torch.float64:
        return False
    if sizes.ndim != 1 or fwAD.unpack_dual(x).tangent is not None:
        return False
    return not (torch.is_grad_enabled() and (x.requires_grad or sizes.requires_grad))


def fast_pose(
    x: torch.Tensor, ref: torch.Tensor, sizes: torch.Tensor
) -> tuple[UpperBodyParams, UpperBodyPose, PartShapes]:
    """The parameters, the posed body and its primitives of packed vectors ``x (B, 16)`` about
    reference shoulders ``ref (B, 2, 4)`` with the size vector ``sizes (S,)``: those of
    ``unpack_params``, ``forward_upper_body`` and ``part_shapes``, as float64 CPU tensors without
    autograd (:func:`fast_pose_applies`)."""
    xn = np.ascontiguousarray(x.detach().numpy().reshape(-1, N_DOF))
    B = xn.shape[0]
    refn = np.ascontiguousarray(ref.detach().expand(B, 2, 4).numpy())
    s = np.ascontiguousarray(sizes.detach().numpy())
    T = np.empty((B, 4, 4))
    joints = np.empty((B, 2, 4, 3))
    rots = np.empty((B, 2, 3, 3, 3))
    q = np.empty((B, 2, 4))
    cap_a, cap_b = np.empty((B, 7, 3)), np.empty((B, 7, 3))
    torso_c = np.empty((B, 3))
    _kernel(xn, refn, s, _IDX, T, joints, rots, q, cap_a, cap_b, torso_c)
    j, r = torch.from_numpy(joints), torch.from_numpy(rots)
    xt = torch.from_numpy(xn)
    arms = xt[:, 6:].reshape(B, 2, 5)
    params = UpperBodyParams(
        xt[:, 0:3], xt[:, 3:6], torch.from_numpy(q), arms[..., 3], arms[..., 4]
    )
    pose = UpperBodyPose(
        T_world_thorax=torch.from_numpy(T),
        shoulder_mm=j[:, :, 0],
        elbow_mm=j[:, :, 1],
        wrist_mm=j[:, :, 2],
        hand_mm=j[:, :, 3],
        R_world_upper=r[:, :, 0],
        R_world_fore=r[:, :, 1],
        R_world_hand=r[:, :, 2],
        sizes=sizes.detach().expand(B, -1),
    )
    si = {n: float(s[i]) for n, i in zip(_NAMES, _IDX, strict=True)}
    th = si["hand_thickness_mm"]
    radii = [si["girdle_radius_mm"], si["neck_radius_mm"], si["head_radius_mm"]]
    radii += [si["upper_arm_radius_mm"], si["forearm_radius_mm"]] * 2
    a0 = int(_IDX[1])
    shapes = PartShapes(
        torso_centre=torch.from_numpy(torso_c),
        torso_R=pose.T_world_thorax[:, :3, :3],
        torso_axes=sizes.detach()[a0 : a0 + 3].expand(B, 3),
        cap_a=torch.from_numpy(cap_a),
        cap_b=torch.from_numpy(cap_b),
        cap_r=torch.tensor(radii, dtype=torch.float64).expand(B, 7),
        hand_centre=pose.hand_mm,
        hand_R=pose.R_world_hand,
        hand_half=torch.tensor(
            [0.5 * (si["hand_length_mm"] - th), 0.5 * (si["hand_width_mm"] - th), 0.5 * th],
            dtype=torch.float64,
        ).expand(B, 3),
    )
    return params, pose, shapes
