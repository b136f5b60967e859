"""Signed distances (mm) to the posed upper body's surface, per part and combined, and samples on
that surface; closed form, batched, differentiable in the pose parameters and the sizes.

Parts (:data:`PART_NAMES`; the index is the part id, right and left arms distinct)::

    0 torso            ellipsoid, axis-aligned with the thorax frame
    1 girdle           capsule along thorax Z (the line between the shoulders)
    2 neck             capsule going up (+Y) from the neck base
    3 head             sphere
    4 right_upper_arm  capsule shoulder → elbow     7 left_upper_arm
    5 right_forearm    capsule elbow → wrist        8 left_forearm
    6 right_hand       flat slab beyond the wrist   9 left_hand

Distances are exact for the capsules, the sphere and the hand slab (a rectangle in the hand frame's
``x–z`` plane swept by a sphere of diameter ``hand_thickness_mm``: flat, so pronation changes it).
The torso ellipsoid uses the first-order estimate ``f / |∇f|`` of ``f = |u / a| − 1`` (``u`` the
point in the ellipsoid's axes, ``a`` its semi-axes): ``d ≈ k₀ (k₀ − 1) / k₁`` with
``k₀ = |u / a|``, ``k₁ = |u / a²|``. It is zero exactly on the surface, has the right sign
everywhere, and its error grows about with the square of the distance: for the default torso's
axes it is below 0.1 mm within 5 mm of the surface and below 1.5 mm within 20 mm (the test
``test_ellipsoid_approximation_error`` holds it to that against the exact distance). The combined distance is the minimum over the parts (exact outside the body).
Sizes come from ``pose.sizes`` (:func:`armtrack.tracker.fitting.upper_kinematics.forward_upper_body`).

Example:
    >>> from armtrack.tracker.fitting.upper_body import UpperBodySizes
    >>> from armtrack.tracker.fitting.upper_kinematics import UpperBodyParams, forward_upper_body
    >>> pose = forward_upper_body(UpperBodyParams.neutral(), UpperBodySizes())
    >>> d = part_distances(pose.elbow_mm[:1], pose)  # the right elbow centre
    >>> round(float(d[0, PART_NAMES.index("right_upper_arm")]), 1)  # one radius inside
    -45.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from armtrack.checks import as_float_tensor, check_last_dims
from armtrack.tracker.fitting.surface import segment_distance
from armtrack.tracker.fitting.upper_body import size_index
from armtrack.tracker.fitting.upper_kinematics import UpperBodyPose, part_frames

__all__ = [
    "CAPSULE_PARTS",
    "HAND_PARTS",
    "N_PARTS",
    "PART_FRAME",
    "PART_NAMES",
    "PartShapes",
    "SurfaceSamples",
    "part_distances",
    "part_frames",
    "part_shapes",
    "surface_distance",
    "surface_samples",
]

PART_NAMES = (
    "torso",
    "girdle",
    "neck",
    "head",
    "right_upper_arm",
    "right_forearm",
    "right_hand",
    "left_upper_arm",
    "left_forearm",
    "left_hand",
)
N_PARTS = len(PART_NAMES)

#: Per part (:data:`PART_NAMES` order) the frame of :func:`part_frames` it is rigid in: the
#: thorax (0) carries torso, girdle, neck and head; then upper arm, forearm and hand of the right
#: arm (1, 2, 3) and of the left (4, 5, 6).
PART_FRAME = (0, 0, 0, 0, 1, 2, 3, 4, 5, 6)

_I = {
    n: size_index(n)
    for n in (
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
        "upper_arm_radius_mm",
        "forearm_radius_mm",
        "hand_length_mm",
        "hand_width_mm",
        "hand_thickness_mm",
    )
}


def _xy0(s: torch.Tensor, i: int) -> torch.Tensor:
    """Thorax-frame point ``(X, Y, 0)`` ``(..., 3)`` from size entries ``i, i + 1``."""
    return torch.cat((s[..., i : i + 2], torch.zeros_like(s[..., :1])), -1)


def _size(s: torch.Tensor, name: str) -> torch.Tensor:
    return s[..., _I[name]]


@dataclass(frozen=True)
class _Geometry:
    """Every part's shape in world mm, batch dims ``...`` (arms ``(..., 2, ·)``)."""

    torso_centre: torch.Tensor  # (..., 3)
    torso_axes: torch.Tensor  # (..., 3)
    girdle: tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # ends (..., 3) ×2, radius (...)
    neck: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    head: tuple[torch.Tensor, torch.Tensor]  # centre (..., 3), radius (...)


def _geometry(pose: UpperBodyPose) -> _Geometry:
    s = pose.sizes
    R, t = pose.R_world_thorax, pose.T_world_thorax[..., :3, 3]

    def w(p: torch.Tensor) -> torch.Tensor:
        return (R @ p[..., None])[..., 0] + t

    ey = torch.zeros_like(s[..., :3])
    ey[..., 1] = 1.0
    ez = torch.zeros_like(s[..., :3])
    ez[..., 2] = 1.0
    gc = _xy0(s, _I["girdle_centre_mm.x"])
    gh = _size(s, "girdle_half_length_mm")[..., None]
    nb = _xy0(s, _I["neck_base_mm.x"])
    nl = _size(s, "neck_length_mm")[..., None]
    return _Geometry(
        torso_centre=w(_xy0(s, _I["torso_centre_mm.x"])),
        torso_axes=s[..., _I["torso_semi_axes_mm.x"] : _I["torso_semi_axes_mm.x"] + 3],
        girdle=(w(gc - gh * ez), w(gc + gh * ez), _size(s, "girdle_radius_mm")),
        neck=(w(nb), w(nb + nl * ey), _size(s, "neck_radius_mm")),
        head=(w(_xy0(s, _I["head_centre_mm.x"])), _size(s, "head_radius_mm")),
    )


def _local(p: torch.Tensor, centre: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Points ``(..., N, 3)`` in a frame (columns of ``R (..., 3, 3)``) at ``centre (..., 3)``."""
    return ((p - centre[..., None, :])[..., None, :] @ R[..., None, :, :])[..., 0, :]


def _ellipsoid(u: torch.Tensor, axes: torch.Tensor) -> torch.Tensor:
    """``k₀ (k₀ − 1) / k₁`` for points ``u (..., N, 3)`` in the ellipsoid's axes → ``(..., N)``."""
    a = axes[..., None, :]
    tiny = torch.finfo(u.dtype).tiny
    k0 = torch.sqrt(((u / a) ** 2).sum(-1) + tiny)
    k1 = torch.sqrt(((u / (a * a)) ** 2).sum(-1) + tiny)
    return k0 * (k0 - 1.0) / k1


def _slab(
    u: torch.Tensor, half_len: torch.Tensor, half_w: torch.Tensor, r: torch.Tensor
) -> torch.Tensor:
    """Exact distance of hand-frame points ``u (..., N, 3)`` to the rectangle ``|x| ≤ half_len``,
    ``y = 0``, ``|z| ≤ half_w`` swept by a sphere of radius ``r`` (all ``(...)``) → ``(..., N)``."""
    qx = torch.relu(u[..., 0].abs() - half_len[..., None])
    qz = torch.relu(u[..., 2].abs() - half_w[..., None])
    return torch.sqrt(qx * qx + u[..., 1] ** 2 + qz * qz + 1e-12) - r[..., None]


@dataclass(frozen=True)
class PartShapes:
    """The posed body's parts as three kinds of primitive (world mm, batch dims ``...``): what
    :func:`part_distances` (and the fit's compiled kernel,
    :mod:`armtrack.tracker.fitting.upper_distance_kernel`) measure distances to.

    Attributes:
        torso_centre, torso_R, torso_axes: ``(..., 3)``, ``(..., 3, 3)``, ``(..., 3)`` the
            torso ellipsoid (centre, axes as columns, semi-axes).
        cap_a, cap_b, cap_r: ``(..., 7, 3)`` ×2 and ``(..., 7)`` capsules ``a → b`` of radius
            ``r``: girdle, neck, head (zero length), right upper arm, right forearm, left upper
            arm, left forearm (:data:`CAPSULE_PARTS`).
        hand_centre, hand_R: ``(..., 2, 3)``, ``(..., 2, 3, 3)`` the hand slabs (right, left).
        hand_half: ``(..., 3)`` the slab's half length, half width and radius.
    """

    torso_centre: torch.Tensor
    torso_R: torch.Tensor
    torso_axes: torch.Tensor
    cap_a: torch.Tensor
    cap_b: torch.Tensor
    cap_r: torch.Tensor
    hand_centre: torch.Tensor
    hand_R: torch.Tensor
    hand_half: torch.Tensor


#: The part ids (:data:`PART_NAMES`) of :attr:`PartShapes.cap_a`'s capsules and of the hands.
CAPSULE_PARTS = (1, 2, 3, 4, 5, 7, 8)
HAND_PARTS = (6, 9)


def part_shapes(pose: UpperBodyPose) -> PartShapes:
    """The primitives of ``pose`` (:class:`PartShapes`), differentiable in pose and sizes."""
    g = _geometry(pose)
    s = pose.sizes
    r_up, r_fore = _size(s, "upper_arm_radius_mm"), _size(s, "forearm_radius_mm")
    sh, el, wr = pose.shoulder_mm, pose.elbow_mm, pose.wrist_mm
    ends = [
        torch.broadcast_tensors(*pair)
        for pair in (
            g.girdle[:2],
            g.neck[:2],
            (g.head[0], g.head[0]),
            (sh[..., 0, :], el[..., 0, :]),
            (el[..., 0, :], wr[..., 0, :]),
            (sh[..., 1, :], el[..., 1, :]),
            (el[..., 1, :], wr[..., 1, :]),
        )
    ]
    th = _size(s, "hand_thickness_mm")
    half = torch.stack(
        (0.5 * (_size(s, "hand_length_mm") - th), 0.5 * (_size(s, "hand_width_mm") - th), 0.5 * th),
        -1,
    )
    return PartShapes(
        torso_centre=g.torso_centre,
        torso_R=pose.R_world_thorax,
        torso_axes=g.torso_axes,
        cap_a=torch.stack([e[0] for e in ends], -2),
        cap_b=torch.stack([e[1] for e in ends], -2),
        cap_r=torch.stack(
            torch.broadcast_tensors(g.girdle[2], g.neck[2], g.head[1], r_up, r_fore, r_up, r_fore),
            -1,
        ),
        hand_centre=pose.hand_mm,
        hand_R=pose.R_world_hand,
        hand_half=half,
    )


def part_distances(points_mm: torch.Tensor, pose: UpperBodyPose) -> torch.Tensor:
    """Signed distance (mm, > 0 outside) of points to every part of the posed body.

    Args:
        points_mm: ``(N, 3)`` or ``(..., N, 3)`` world points, mm, broadcasting with the pose.
        pose: an :class:`armtrack.tracker.fitting.upper_kinematics.UpperBodyPose`, batch ``...``.

    Returns:
        ``(..., N, P)`` distances, the last dim in :data:`PART_NAMES` order.

    Raises:
        ValueError: points not of shape ``(..., N, 3)``.
    """
    p = as_float_tensor(points_mm, "points_mm").to(pose.sizes)
    check_last_dims(p, "points_mm", (3,), "world points in mm")
    if p.ndim < 2:
        raise ValueError(f"points_mm: expected shape (..., N, 3), got {tuple(p.shape)}")
    sh = part_shapes(pose)
    torso = _ellipsoid(_local(p, sh.torso_centre, sh.torso_R), sh.torso_axes)
    # segment_distance of (..., 1, N, 3) points to the (..., 7, 3) capsules' axes: (..., 7, N)
    caps = segment_distance(p[..., None, :, :], sh.cap_a, sh.cap_b).transpose(-1, -2)
    caps = caps - sh.cap_r[..., None, :]
    rel = p[..., :, None, :] - sh.hand_centre[..., None, :, :]  # (..., N, 2, 3)
    uh = (rel[..., None, :] @ sh.hand_R[..., None, :, :, :])[..., 0, :]
    h = sh.hand_half[..., None, :]
    hands = _slab(uh, h[..., 0], h[..., 1], h[..., 2])  # (..., N, 2)
    torso, caps, hands = _broadcast_rows(torso[..., None], caps, hands)
    return torch.cat((torso, caps[..., :5], hands[..., :1], caps[..., 5:], hands[..., 1:]), dim=-1)


def _broadcast_rows(*t: torch.Tensor) -> list[torch.Tensor]:
    """Broadcast ``(..., N, k_i)`` tensors over every dim but the last."""
    shape = torch.broadcast_shapes(*(x.shape[:-1] for x in t))
    return [x.expand(*shape, x.shape[-1]) for x in t]


def surface_distance(points_mm: torch.Tensor, pose: UpperBodyPose) -> torch.Tensor:
    """Signed distance ``(..., N)`` (mm, > 0 outside) to the whole body: the minimum over
    :func:`part_distances` (exact outside the body; inside, the deepest part's depth)."""
    return part_distances(points_mm, pose).amin(-1)


# ---------------------------------------------------------------------------------- samples


@dataclass(frozen=True)
class SurfaceSamples:
    """Points on the posed body's surface (model → data terms).

    Attributes:
        points_mm: ``(..., M, 3)`` world points on the surface, differentiable.
        normals: ``(..., M, 3)`` outward unit normals.
        part: ``(M,)`` int64 part id (:data:`PART_NAMES`) of each sample.
        exposed: ``(..., M)`` bool, the sample is not inside another part (by more than 1 mm);
            ``None`` when :func:`surface_samples` was asked not to test it.
    """

    points_mm: torch.Tensor
    normals: torch.Tensor
    part: torch.Tensor
    exposed: torch.Tensor | None


def _fibonacci(n: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``(n, 3)`` near-uniform unit directions (the Fibonacci sphere)."""
    i = torch.arange(n, dtype=dtype, device=device) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = i * (math.pi * (3.0 - math.sqrt(5.0)))
    r = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    return torch.stack((r * torch.cos(phi), r * torch.sin(phi), z), -1)


def _capsule_template(n: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Unit template: ``(K, 4)`` rows ``(t, dx, dy, dz)`` — the axis point at fraction ``t`` and the
    unit normal in the capsule's frame (axis along local x) — side rings, then both caps."""
    n_len, n_ring = n, 2 * n
    t = (torch.arange(n_len, dtype=dtype, device=device) + 0.5) / n_len
    phi = torch.arange(n_ring, dtype=dtype, device=device) * (2.0 * math.pi / n_ring)
    tt, pp = torch.meshgrid(t, phi, indexing="ij")
    side = torch.stack((tt, torch.zeros_like(tt), torch.cos(pp), torch.sin(pp)), -1).reshape(-1, 4)
    dirs = _fibonacci(2 * ((n * n + 1) // 2), dtype, device)[:, [2, 0, 1]]  # axis first
    start = dirs[dirs[:, 0] < 0]
    end = dirs[dirs[:, 0] > 0]
    caps = torch.cat(
        (
            torch.cat((torch.zeros_like(start[:, :1]), start), -1),
            torch.cat((torch.ones_like(end[:, :1]), end), -1),
        )
    )
    return torch.cat((side, caps))


def _capsule_samples(
    a: torch.Tensor, b: torch.Tensor, r: torch.Tensor, R: torch.Tensor, tmpl: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Samples ``(..., K, 3)`` and normals on the capsule ``a → b (..., 3)`` of radius ``r (...)``;
    ``R (..., 3, 3)`` a frame whose column 0 is along ``b − a``."""
    n_world = (R[..., None, :, :] @ tmpl[:, 1:, None])[..., 0]  # (..., K, 3)
    axis_pt = a[..., None, :] + tmpl[:, :1] * (b - a)[..., None, :]
    return axis_pt + r[..., None, None] * n_world, n_world


def _frame_from_axis(axis: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
    """A rotation ``(..., 3, 3)`` with column 0 along ``axis`` and column 1 along ``side``
    (both unit and orthogonal)."""
    return torch.stack((axis, side, torch.linalg.cross(axis, side, dim=-1)), -1)


def surface_samples(
    pose: UpperBodyPose, density: int = 6, *, exposed: bool = True
) -> SurfaceSamples:
    """Points on every part's surface, a fixed pattern per part (so the count ``M`` depends only
    on ``density``), moving with the pose and the sizes (differentiable in both).

    Per capsule ``density`` rings of ``2·density`` points and ``density²`` points over the two
    caps; per sphere or ellipsoid ``4·density²`` points; per hand ``2·density²`` points on its
    faces and ``4·density + 4`` on its rim.

    Args:
        pose: an :class:`armtrack.tracker.fitting.upper_kinematics.UpperBodyPose`, batch ``...``.
        density: samples per unit of the pattern (≥ 2).
        exposed: test which samples lie inside another part (``SurfaceSamples.exposed``; a
            distance query of every sample to every part); ``False`` skips it (``None``), for
            callers that hold the exposure of an earlier call.

    Raises:
        ValueError: ``density < 2``.
    """
    if int(density) != density or density < 2:
        raise ValueError(f"density: expected an integer >= 2, got {density!r}")
    n = int(density)
    s = pose.sizes
    dt, dev = s.dtype, s.device
    g = _geometry(pose)
    R_t = pose.R_world_thorax
    cap = _capsule_template(n, dt, dev)
    sph = _fibonacci(4 * n * n, dt, dev)
    pts: list[torch.Tensor] = []
    nrm: list[torch.Tensor] = []
    ids: list[int] = []

    def add(p: torch.Tensor, nn: torch.Tensor, part: int) -> None:
        pts.append(p)
        nrm.append(nn)
        ids.extend([part] * p.shape[-2])

    # torso ellipsoid: directions scaled by the semi-axes; normal ∝ u / a²
    a = g.torso_axes[..., None, :]
    u = sph * a
    nl = u / (a * a)
    nl = nl / torch.linalg.vector_norm(nl, dim=-1, keepdim=True)
    add(
        g.torso_centre[..., None, :] + (R_t[..., None, :, :] @ u[..., None])[..., 0],
        (R_t[..., None, :, :] @ nl[..., None])[..., 0],
        0,
    )
    # girdle (axis thorax Z, side thorax X) and neck (axis thorax Y, side thorax Z)
    R_g = _frame_from_axis(R_t[..., :, 2], R_t[..., :, 0])
    R_n = _frame_from_axis(R_t[..., :, 1], R_t[..., :, 2])
    for part, (ga, gb, gr), Rf in ((1, g.girdle, R_g), (2, g.neck, R_n)):
        add(*_capsule_samples(ga, gb, gr, Rf, cap), part)
    hc, hr = g.head
    dirs = (R_t[..., None, :, :] @ sph[..., None])[..., 0]  # turning with the thorax: rigid
    add(hc[..., None, :] + hr[..., None, None] * dirs, dirs, 3)
    # arms
    th = _size(s, "hand_thickness_mm")
    half_len = 0.5 * (_size(s, "hand_length_mm") - th)
    half_w = 0.5 * (_size(s, "hand_width_mm") - th)
    hand_local, hand_n = _hand_template(n, half_len, half_w, 0.5 * th)
    for k in range(2):
        base = 4 + 3 * k
        add(
            *_capsule_samples(
                pose.shoulder_mm[..., k, :],
                pose.elbow_mm[..., k, :],
                _size(s, "upper_arm_radius_mm"),
                pose.R_world_upper[..., k, :, :],
                cap,
            ),
            base,
        )
        add(
            *_capsule_samples(
                pose.elbow_mm[..., k, :],
                pose.wrist_mm[..., k, :],
                _size(s, "forearm_radius_mm"),
                pose.R_world_fore[..., k, :, :],
                cap,
            ),
            base + 1,
        )
        Rh = pose.R_world_hand[..., k, None, :, :]
        add(
            pose.hand_mm[..., k, None, :] + (Rh @ hand_local[..., None])[..., 0],
            (Rh @ hand_n[..., None])[..., 0],
            base + 2,
        )
    batch = pose.batch_shape
    points = torch.cat([p.expand(*batch, *p.shape[-2:]) for p in pts], -2)
    normals = torch.cat([q.expand(*batch, *q.shape[-2:]) for q in nrm], -2)
    part = torch.tensor(ids, dtype=torch.int64, device=dev)
    if not exposed:
        return SurfaceSamples(points_mm=points, normals=normals, part=part, exposed=None)
    with torch.no_grad():
        d = part_distances(points.detach(), pose.detach())
        own = torch.nn.functional.one_hot(part, N_PARTS).to(torch.bool)
        d = d.masked_fill(own, math.inf)
        out = d.amin(-1) > -1.0
    return SurfaceSamples(points_mm=points, normals=normals, part=part, exposed=out)


def _hand_template(
    n: int, half_len: torch.Tensor, half_w: torch.Tensor, r: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Hand-frame samples ``(..., K, 3)`` and normals on the slab: an ``n × n`` grid on each face
    (``y = ±r``) and ``4n + 4`` points around the rim's mid-line (``y = 0``)."""
    dt, dev = half_len.dtype, half_len.device
    f = (torch.arange(n, dtype=dt, device=dev) + 0.5) / n * 2.0 - 1.0  # (-1, 1)
    fx, fz = torch.meshgrid(f, f, indexing="ij")
    fx, fz = fx.reshape(-1), fz.reshape(-1)
    hl, hw, rr = half_len[..., None], half_w[..., None], r[..., None]
    faces, normals = [], []
    for sign in (1.0, -1.0):
        faces.append(torch.stack(torch.broadcast_tensors(fx * hl, sign * rr, fz * hw), -1))
        nn = torch.tensor([0.0, sign, 0.0], dtype=dt, device=dev)
        normals.append(nn.expand(*faces[-1].shape))
    # rim (mid-line y = 0): n points along each straight edge, pushed out by r, and one point at
    # 45° on each rounded corner
    zero = torch.zeros_like(hl * f)
    one = torch.ones_like(zero)
    rim_parts = [(f * hl, sgn * (hw + rr) * one, zero, sgn * one) for sgn in (1.0, -1.0)] + [
        (sgn * (hl + rr) * one, f * hw, sgn * one, zero) for sgn in (1.0, -1.0)
    ]
    c = math.sqrt(0.5)
    for sx in (1.0, -1.0):
        for sz in (1.0, -1.0):
            rim_parts.append(
                (sx * (hl + c * rr), sz * (hw + c * rr), sx * c + 0 * hl, sz * c + 0 * hl)
            )
    rim = torch.cat(
        [
            torch.stack(torch.broadcast_tensors(x, torch.zeros_like(x), z), -1)
            for x, z, _, _ in rim_parts
        ],
        -2,
    )
    rim_n = torch.cat(
        [
            torch.stack(torch.broadcast_tensors(nx, torch.zeros_like(nx), nz), -1)
            for _, _, nx, nz in rim_parts
        ],
        -2,
    )
    faces.append(rim)
    normals.append(rim_n.expand(*rim.shape))
    return torch.cat(faces, -2), torch.cat(normals, -2)
