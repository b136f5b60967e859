"""Distances to the arm's and the torso's surfaces, the robust kernel, and the cloud points a
frame's fit uses (:func:`select_arm_points`).

The arm's surface is the union of the upper-arm and forearm capsules (segments shoulder → elbow
and elbow → wrist, radii from :class:`armtrack.tracker.fitting.body.ArmBody`) and the hand (a capsule or an
ellipsoid); the torso's is its ellipsoid, the shoulder girdle and the neck and head. Distances
are signed (negative inside), in millimetres, batched over leading dimensions of the pose.
:mod:`armtrack.tracker.fitting.objective` builds the fit's objective on them.

Example:
    >>> import torch
    >>> from armtrack.tracker.fitting.kinematics import forward_kinematics
    >>> pose = forward_kinematics(torch.tensor([1.0, 0, 0, 0]), torch.tensor(0.5), ArmBody())
    >>> d = surface_distance(pose.elbow_mm[None], pose, ArmBody())
    >>> round(float(d), 1)  # the elbow centre lies one upper-arm radius inside the surface
    -45.0
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch

from armtrack.tracker.fitting.body import ArmBody
from armtrack.tracker.fitting.fit_config import FitConfig
from armtrack.tracker.fitting.kinematics import ArmPose

__all__ = [
    "irls_weight",
    "robust_kernel",
    "segment_distance",
    "select_arm_points",
    "surface_distance",
    "torso_distance",
]


def robust_kernel(d: torch.Tensor, kind: str, scale: float) -> torch.Tensor:
    """Robust cost ``ρ(d)`` of distances ``d (...)`` in mm (same units as ``scale``).

    ``geman_mcclure``: ``d²/(d² + σ²)``; ``truncated``: ``min((d/σ)², 1)``; ``huber``:
    ``(d/σ)²/2`` inside ``σ``, ``|d|/σ − 1/2`` outside. ``ρ(0) = 0``; the first two are bounded by 1.
    """
    r = d / scale
    r2 = r * r
    if kind == "geman_mcclure":
        return r2 / (r2 + 1.0)
    if kind == "truncated":
        return torch.clamp(r2, max=1.0)
    if kind == "huber":
        a = r.abs()
        return torch.where(a <= 1.0, 0.5 * r2, a - 0.5)
    raise ValueError(f"robust: expected geman_mcclure, huber or truncated, got {kind!r}")


def irls_weight(r: torch.Tensor, kind: str, scale: float) -> torch.Tensor:
    """``ρ'(r) / (2 r)`` of :func:`robust_kernel`: the weight with which residual ``r`` enters a
    Gauss–Newton step (iteratively reweighted least squares)."""
    s2 = scale * scale
    if kind == "geman_mcclure":
        return s2 / (r * r + s2) ** 2
    if kind == "truncated":
        return torch.where(r.abs() < scale, torch.full_like(r, 1.0 / s2), torch.zeros_like(r))
    a = r.abs()
    return torch.where(a <= scale, torch.full_like(r, 0.5 / s2), 0.5 / (scale * a.clamp_min(1e-12)))


def segment_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance of points ``p (..., N, 3)`` to segments ``a → b (..., 3)`` → ``(..., N)``."""
    ab = (b - a)[..., None, :]
    ap = p - a[..., None, :]
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)
    diff = ap - t[..., None] * ab
    return torch.sqrt((diff * diff).sum(-1) + 1e-12)


def _ellipsoid_distance(
    p: torch.Tensor, centre: torch.Tensor, R: torch.Tensor, semi_axes: torch.Tensor
) -> torch.Tensor:
    """Approximate signed distance of ``p (..., N, 3)`` to ellipsoids (radial scaling) → ``(..., N)``."""
    u = ((p - centre[..., None, :])[..., None, :] @ R[..., None, :, :])[..., 0, :]
    s = u / semi_axes
    k = torch.sqrt((s * s).sum(-1) + 1e-12)
    n = torch.sqrt((u * u).sum(-1) + 1e-12)
    return n * (1.0 - 1.0 / k.clamp_min(1e-6))


def surface_distance(
    points_mm: torch.Tensor, pose: ArmPose, body: ArmBody, hand: str = "capsule"
) -> torch.Tensor:
    """Signed distance (mm, > 0 outside) of points to the posed arm's surface.

    The surface is the union of the upper-arm capsule, the forearm capsule and the hand:
    ``hand="capsule"`` (the tracker's default) a round capsule along the forearm's axis covering
    the hand ellipsoid's length, of radius the mean of its two cross-section semi-axes;
    ``"ellipsoid"`` the flat ellipsoid of :class:`armtrack.tracker.fitting.body.HandShape` (radial-scaling
    distance, exact on its axes); ``"none"`` no hand. Capsules are rotationally symmetric, so
    ``(R · Rx(π), −β)`` gives the same distances as ``(R, β)`` for every hand model.

    Args:
        points_mm: ``(N, 3)`` or ``(..., N, 3)`` world points, mm.
        pose: an :class:`armtrack.tracker.fitting.kinematics.ArmPose` with batch dims ``...``.
        body: the sizes the pose was computed with.
        hand: ``capsule``, ``ellipsoid`` or ``none``.

    Returns:
        ``(..., N)`` distances, mm.
    """
    up = segment_distance(points_mm, pose.shoulder_mm, pose.elbow_mm) - body.upper_arm.radius_mm
    fore = segment_distance(points_mm, pose.elbow_mm, pose.wrist_mm) - body.forearm.radius_mm
    d = torch.minimum(up, fore)
    if hand == "none":
        return d
    if hand == "ellipsoid":
        semi = torch.tensor(
            body.hand.semi_axes_mm, dtype=pose.hand_mm.dtype, device=pose.hand_mm.device
        )
        return torch.minimum(
            d, _ellipsoid_distance(points_mm, pose.hand_mm, pose.R_world_fore, semi)
        )
    if hand != "capsule":
        raise ValueError(f"hand: expected capsule, ellipsoid or none, got {hand!r}")
    sx, sy, sz = body.hand.semi_axes_mm
    r = 0.5 * (sy + sz)
    x_axis = pose.R_world_fore[..., :, 0]
    a = pose.hand_mm - (sx - r) * x_axis
    b = pose.hand_mm + (sx - r) * x_axis
    return torch.minimum(d, segment_distance(points_mm, a, b) - r)


def torso_distance(
    points_mm: torch.Tensor, body: ArmBody, T_world_thorax: torch.Tensor
) -> torch.Tensor:
    """Approximate distance (mm, > 0 outside) of world points ``(N, 3)`` to the torso → ``(N,)``.

    The torso is the trunk ellipsoid, the shoulder-girdle capsule, and the neck capsule and head
    sphere when ``body.head`` is set (the shapes of :func:`armtrack.tracker.fitting.body.body_primitives`).
    """
    T = T_world_thorax.to(points_mm)
    p = (points_mm - T[:3, 3]) @ T[:3, :3]  # thorax frame
    t = body.torso

    def v(x: Sequence[float]) -> torch.Tensor:
        return torch.tensor(x, dtype=p.dtype, device=p.device)

    d = _ellipsoid_distance(p, v(t.centre_mm), torch.eye(3, dtype=p.dtype), v(t.semi_axes_mm))
    gc, h = v(t.girdle_centre_mm), t.girdle_half_length_mm
    off = v((0.0, 0.0, h))
    d = torch.minimum(d, segment_distance(p, gc - off, gc + off) - t.girdle_radius_mm)
    if body.head is not None:
        nb = v(body.head.neck_base_mm)
        top = nb + v((0.0, body.head.neck_length_mm, 0.0))
        d = torch.minimum(d, segment_distance(p, nb, top) - body.head.neck_radius_mm)
        hc = v(body.head.head_centre_mm)
        d = torch.minimum(d, torch.linalg.vector_norm(p - hc, dim=-1) - body.head.head_radius_mm)
    return d


def _arm_reach_mm(body: ArmBody) -> float:
    return (
        body.upper_arm.length_mm
        + body.forearm.length_mm
        + body.hand.offset_mm
        + max(body.hand.semi_axes_mm)
    )


def select_arm_points(
    points_mm: np.ndarray | torch.Tensor,
    body: ArmBody,
    T_world_thorax: torch.Tensor,
    cfg: FitConfig,
    *,
    predicted: ArmPose | None = None,
    seed: int = 0,
) -> torch.Tensor:
    """The cloud points the fit uses, float64 ``(M, 3)`` world mm (see the module docstring).

    Args:
        points_mm: ``(N, 3)`` the frame's fused cloud, world mm.
        body: the arm's sizes.
        T_world_thorax: ``(4, 4)`` the known torso pose.
        cfg: reach, torso and crop margins, ``max_points``.
        predicted: an unbatched warm-start pose; points far from it are dropped when given.
        seed: seeds the subsampling.
    """
    p = torch.as_tensor(np.asarray(points_mm, dtype=np.float64)).reshape(-1, 3)
    T = torch.as_tensor(T_world_thorax, dtype=torch.float64)
    if p.shape[0] == 0:
        return p
    p = p[torch.isfinite(p).all(-1)]
    shoulder = T[:3, :3] @ torch.tensor(body.shoulder_offset_mm, dtype=torch.float64) + T[:3, 3]
    keep = (
        torch.linalg.vector_norm(p - shoulder, dim=-1) < _arm_reach_mm(body) + cfg.reach_margin_mm
    )
    p = p[keep]
    g = torch.Generator().manual_seed(int(seed))
    if p.shape[0] > 4 * cfg.max_points:  # thin out first: the tests below are per point
        p = p[torch.randperm(p.shape[0], generator=g)[: 4 * cfg.max_points]]
    if p.shape[0]:
        p = p[torso_distance(p, body, T) > cfg.torso_margin_mm]
    if predicted is not None and p.shape[0]:
        pred = _as_float64(predicted.detach())
        p = p[surface_distance(p, pred, body, cfg.hand).abs() < cfg.crop_margin_mm]
    if p.shape[0] > cfg.max_points:
        p = p[torch.randperm(p.shape[0], generator=g)[: cfg.max_points]]
    return p


def _as_float64(pose: ArmPose) -> ArmPose:
    return ArmPose(
        **{f.name: getattr(pose, f.name).to(torch.float64) for f in dataclasses.fields(pose)}
    )
