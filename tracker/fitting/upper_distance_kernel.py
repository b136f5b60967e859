"""A compiled kernel for the fit's hot path: each cloud point's signed distance to the nearest
part of the posed upper body, that part, and the distance's gradient in space.

:func:`nearest_part_distances` gives what ``part_distances(points, pose).min(-1)`` gives, plus
``∂d/∂p``, in one pass over points and parts; the Levenberg–Marquardt fit
(:mod:`armtrack.tracker.fitting.upper_objective`) needs exactly these per iteration. The
reference is :func:`armtrack.tracker.fitting.upper_surface.part_distances` (torch, autograd):
the kernel reads the same primitives (:func:`~armtrack.tracker.fitting.upper_surface.part_shapes`)
and ``tests/tracker/test_upper_fast.py`` pins its values, parts and gradients to the reference.
Why a kernel: the torch version spends its time dispatching some 150 small operations on
tensors of a few thousand elements; here each point costs ten primitive tests of a few dozen
floating-point operations (timings: ``benchmarks/bench_upper_track.py``).

The kernel runs on the CPU in float64 (:mod:`numba`, compiled once and cached on disk); inputs
of other dtypes are converted and the outputs converted back. Tensors on another device take
the torch reference (:func:`nearest_part_distances_torch`).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from armtrack.tracker.fitting.upper_kinematics import UpperBodyPose
from armtrack.tracker.fitting.upper_surface import (
    CAPSULE_PARTS,
    HAND_PARTS,
    N_PARTS,
    PartShapes,
    part_distances,
    part_shapes,
)

__all__ = ["nearest_part_distances", "nearest_part_distances_torch"]


@numba.njit(cache=True, nogil=True)
def _kernel(
    pts: np.ndarray,  # (B, N, 3)
    tc: np.ndarray,  # (B, 3)
    tR: np.ndarray,  # (B, 3, 3)
    ta: np.ndarray,  # (B, 3)
    ca: np.ndarray,  # (B, 7, 3)
    cb: np.ndarray,  # (B, 7, 3)
    cr: np.ndarray,  # (B, 7)
    hc: np.ndarray,  # (B, 2, 3)
    hR: np.ndarray,  # (B, 2, 3, 3)
    hh: np.ndarray,  # (B, 3)
    cap_ids: np.ndarray,  # (7,)
    hand_ids: np.ndarray,  # (2,)
    exclude: np.ndarray,  # (N,) int64: a part each point ignores (-1: none)
    d_out: np.ndarray,  # (B, N)
    g_out: np.ndarray,  # (B, N, 3)
    part_out: np.ndarray,  # (B, N) int64
) -> None:
    B, N = pts.shape[0], pts.shape[1]
    tiny = 2.2250738585072014e-308
    for b in range(B):
        for i in range(N):
            px, py, pz = pts[b, i, 0], pts[b, i, 1], pts[b, i, 2]
            # torso: k0 (k0 - 1) / k1 in the ellipsoid's axes (as upper_surface._ellipsoid)
            rx, ry, rz = px - tc[b, 0], py - tc[b, 1], pz - tc[b, 2]
            u0 = rx * tR[b, 0, 0] + ry * tR[b, 1, 0] + rz * tR[b, 2, 0]
            u1 = rx * tR[b, 0, 1] + ry * tR[b, 1, 1] + rz * tR[b, 2, 1]
            u2 = rx * tR[b, 0, 2] + ry * tR[b, 1, 2] + rz * tR[b, 2, 2]
            a0, a1, a2 = ta[b, 0], ta[b, 1], ta[b, 2]
            s0, s1, s2 = u0 / a0, u1 / a1, u2 / a2
            k0 = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2 + tiny)
            w0, w1, w2 = s0 / a0, s1 / a1, s2 / a2
            k1 = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2 + tiny)
            best = k0 * (k0 - 1.0) / k1 if exclude[i] != 0 else math.inf
            # ∂d/∂u = (2 k0 - 1) ∂k0 / k1 - k0 (k0 - 1) ∂k1 / k1², with w = u / a²,
            # ∂k0 = w / k0 and ∂k1 = w / (a² k1)
            c0 = (2.0 * k0 - 1.0) / (k0 * k1)
            c1 = k0 * (k0 - 1.0) / (k1 * k1 * k1)
            gu0 = (c0 - c1 / (a0 * a0)) * w0
            gu1 = (c0 - c1 / (a1 * a1)) * w1
            gu2 = (c0 - c1 / (a2 * a2)) * w2
            gx = tR[b, 0, 0] * gu0 + tR[b, 0, 1] * gu1 + tR[b, 0, 2] * gu2
            gy = tR[b, 1, 0] * gu0 + tR[b, 1, 1] * gu1 + tR[b, 1, 2] * gu2
            gz = tR[b, 2, 0] * gu0 + tR[b, 2, 1] * gu1 + tR[b, 2, 2] * gu2
            bpart = 0
            # capsules (as surface.segment_distance minus the radius), in part-id order with
            # the hands interleaved so that ties resolve to the lower part id as torch's min does
            for c in range(7):
                abx = cb[b, c, 0] - ca[b, c, 0]
                aby = cb[b, c, 1] - ca[b, c, 1]
                abz = cb[b, c, 2] - ca[b, c, 2]
                apx, apy, apz = px - ca[b, c, 0], py - ca[b, c, 1], pz - ca[b, c, 2]
                den = abx * abx + aby * aby + abz * abz
                t = (apx * abx + apy * aby + apz * abz) / max(den, 1e-12)
                t = min(max(t, 0.0), 1.0)
                dx, dy, dz = apx - t * abx, apy - t * aby, apz - t * abz
                nrm = math.sqrt(dx * dx + dy * dy + dz * dz + 1e-12)
                d = nrm - cr[b, c]
                if cap_ids[c] == exclude[i]:
                    continue
                if d < best or (d == best and cap_ids[c] < bpart):
                    best, bpart = d, cap_ids[c]
                    gx, gy, gz = dx / nrm, dy / nrm, dz / nrm
            # hands: the rectangle |x| <= L, y = 0, |z| <= W swept by a sphere of radius r
            for h in range(2):
                rx, ry, rz = px - hc[b, h, 0], py - hc[b, h, 1], pz - hc[b, h, 2]
                v0 = rx * hR[b, h, 0, 0] + ry * hR[b, h, 1, 0] + rz * hR[b, h, 2, 0]
                v1 = rx * hR[b, h, 0, 1] + ry * hR[b, h, 1, 1] + rz * hR[b, h, 2, 1]
                v2 = rx * hR[b, h, 0, 2] + ry * hR[b, h, 1, 2] + rz * hR[b, h, 2, 2]
                qx = max(abs(v0) - hh[b, 0], 0.0)
                qz = max(abs(v2) - hh[b, 1], 0.0)
                nrm = math.sqrt(qx * qx + v1 * v1 + qz * qz + 1e-12)
                d = nrm - hh[b, 2]
                if hand_ids[h] == exclude[i]:
                    continue
                if d < best or (d == best and hand_ids[h] < bpart):
                    best, bpart = d, hand_ids[h]
                    e0 = (qx if v0 >= 0 else -qx) / nrm
                    e1 = v1 / nrm
                    e2 = (qz if v2 >= 0 else -qz) / nrm
                    gx = hR[b, h, 0, 0] * e0 + hR[b, h, 0, 1] * e1 + hR[b, h, 0, 2] * e2
                    gy = hR[b, h, 1, 0] * e0 + hR[b, h, 1, 1] * e1 + hR[b, h, 1, 2] * e2
                    gz = hR[b, h, 2, 0] * e0 + hR[b, h, 2, 1] * e1 + hR[b, h, 2, 2] * e2
            d_out[b, i] = best
            g_out[b, i, 0], g_out[b, i, 1], g_out[b, i, 2] = gx, gy, gz
            part_out[b, i] = bpart


def _np(t: torch.Tensor, shape: tuple[int, ...]) -> np.ndarray:
    return np.ascontiguousarray(t.detach().expand(*shape).to(torch.float64).numpy())


def nearest_part_distances(
    points_mm: torch.Tensor,
    pose: UpperBodyPose,
    exclude: torch.Tensor | None = None,
    shapes: PartShapes | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per point the signed distance to the nearest part ``(B, N)`` (mm), that part's id
    ``(B, N)`` int64 (:data:`~armtrack.tracker.fitting.upper_surface.PART_NAMES`), and the
    distance's gradient in space ``(B, N, 3)`` (unit length outside every part, the ellipsoid's
    estimate excepted); no autograd (the gradient is returned instead).

    Args:
        points_mm: ``(N, 3)`` or ``(B, N, 3)`` world points, mm.
        pose: the posed body, batch ``(B,)``.
        exclude: ``(N,)`` int64, a part each point leaves out (a surface sample's own part, to
            ask whether it lies inside another); ``-1`` none. Default none.
        shapes: ``part_shapes(pose)`` when the caller has them (the compiled kinematics').
    """
    if points_mm.device.type != "cpu":
        return nearest_part_distances_torch(points_mm, pose, exclude)
    B = pose.batch_shape[0]
    N = points_mm.shape[-2]
    sh = part_shapes(pose.detach()) if shapes is None else shapes
    d = np.empty((B, N))
    g = np.empty((B, N, 3))
    part = np.empty((B, N), dtype=np.int64)
    _kernel(
        _np(points_mm, (B, N, 3)),
        _np(sh.torso_centre, (B, 3)),
        _np(sh.torso_R, (B, 3, 3)),
        _np(sh.torso_axes, (B, 3)),
        _np(sh.cap_a, (B, 7, 3)),
        _np(sh.cap_b, (B, 7, 3)),
        _np(sh.cap_r, (B, 7)),
        _np(sh.hand_centre, (B, 2, 3)),
        _np(sh.hand_R, (B, 2, 3, 3)),
        _np(sh.hand_half, (B, 3)),
        _CAP_IDS,
        _HAND_IDS,
        np.full(N, -1, dtype=np.int64)
        if exclude is None
        else np.ascontiguousarray(exclude.detach().cpu().numpy().astype(np.int64)),
        d,
        g,
        part,
    )
    dt = pose.sizes.dtype
    return torch.from_numpy(d).to(dt), torch.from_numpy(part), torch.from_numpy(g).to(dt)


def nearest_part_distances_torch(
    points_mm: torch.Tensor, pose: UpperBodyPose, exclude: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`nearest_part_distances` by the torch reference (``part_distances`` and autograd),
    on any device."""
    B = pose.batch_shape[0]
    pose = pose.detach()
    with torch.enable_grad():
        p = points_mm.detach().to(pose.sizes).expand(B, -1, 3).clone().requires_grad_(True)
        D = part_distances(p, pose)
        if exclude is not None:
            skip = torch.nn.functional.one_hot(exclude.clamp_min(0), N_PARTS).to(torch.bool)
            D = D.masked_fill(skip & (exclude[:, None] >= 0), math.inf)
        d, part = D.min(-1)
        (g,) = torch.autograd.grad(d.sum(), p)
    return d.detach(), part, g


_CAP_IDS = np.array(CAPSULE_PARTS, dtype=np.int64)
_HAND_IDS = np.array(HAND_PARTS, dtype=np.int64)
