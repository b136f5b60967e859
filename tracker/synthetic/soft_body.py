"""The blended upper-body surface: a smooth union of signed distances, meshed per frame.

The body of :mod:`armtrack.tracker.synthetic.upper_body` is drawn as one soft object (the
metaball-style surface of Plänkers & Fua): each part is a signed distance (mm, negative inside)
of tapered capsules (round cones) and ellipsoids, optionally displaced by a smooth seeded field
glued to the part (clothing-like folds of a few mm), and the parts are joined with the polynomial
smooth minimum ``smin_k(a, b) = min(a, b) − h² k / 4``, ``h = max(k − |a − b|, 0) / k``. Only
neighbours in the body are blended (torso pieces with each other, torso–upper arm, upper arm–forearm,
forearm–hand); parts that merely touch (a hand on the belly) meet with a plain minimum.

The zero level set is meshed with marching cubes (:func:`skimage.measure.marching_cubes`) on a grid
of ``grid_mm``, evaluated densely only in blocks that the surface can cross (a coarse pass at the
block centres with a Lipschitz margin), and each face is labelled with the part nearest to it.

Part ids (label images): 0 background, 1 torso (with neck and head), 2 right upper arm,
3 right forearm, 4 right hand, 5 left upper arm, 6 left forearm, 7 left hand.

Example:
    >>> from armtrack.tracker.synthetic.upper_body import UpperBodyPose, UpperBodySizes
    >>> mesh = body_mesh(UpperBodyPose.rest(1), UpperBodySizes(), SoftBodyConfig(grid_mm=20.0))
    >>> sorted(set(mesh.part_ids.tolist()))
    [1, 2, 3, 4, 5, 6, 7]
"""

from __future__ import annotations

import dataclasses
from typing import Annotated

import numpy as np
from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass

from armtrack.config import STRICT_FINITE
from armtrack.tracker.synthetic.upper_body import (
    ARM_SIDES,
    UpperBodyJoints,
    UpperBodyPose,
    UpperBodySizes,
    forward_kinematics,
)

__all__ = [
    "PART_NAMES",
    "BodyMesh",
    "SoftBodyConfig",
    "body_mesh",
    "body_sdf",
    "smooth_min",
]

#: Part id → name (label images of upper-body scenes).
PART_NAMES = {
    1: "torso",
    2: "right_upper_arm",
    3: "right_forearm",
    4: "right_hand",
    5: "left_upper_arm",
    6: "left_forearm",
    7: "left_hand",
}
_ARM_IDS = {"right": (2, 3, 4), "left": (5, 6, 7)}
_FAR = 1.0e4  # distance given to points far from a primitive (beyond its culling box)
_LIPSCHITZ = 1.5  # bound on |∇ sdf| (smooth min, approximate ellipsoid distance, noise)
_BLOCK = 8  # cells per block side of the sparse evaluation


@dataclass(config=STRICT_FINITE)
class SoftBodyConfig:
    """How the blended surface is built and meshed."""

    grid_mm: Annotated[float, Field(gt=0.5, le=50.0)] = 8.0
    """Marching-cubes cell size, mm (finer: smoother silhouettes, slower)."""
    blend_mm: Annotated[float, Field(ge=0.0, le=200.0)] = 30.0
    """Smooth-union radius ``k`` at the joints, mm (0: a plain union of the parts)."""
    noise_mm: Annotated[float, Field(ge=0.0, le=20.0)] = 2.0
    """Amplitude (standard deviation) of the clothing-like surface displacement, mm (0: none)."""
    noise_wavelength_mm: tuple[float, float] = (60.0, 160.0)
    """Wavelength band of the displacement, mm (low, high)."""
    noise_seed: int = 0
    """Seed of the displacement field (each part derives its own)."""

    @model_validator(mode="after")
    def _band(self) -> SoftBodyConfig:
        lo, hi = self.noise_wavelength_mm
        if not 0 < lo <= hi:
            raise ValueError(
                f"noise_wavelength_mm must be (low, high) with 0 < low ≤ high, got {self.noise_wavelength_mm}"
            )
        return self


@dataclasses.dataclass(frozen=True)
class BodyMesh:
    """One frame's body surface in world mm.

    Attributes:
        vertices: ``(V, 3)`` float64.
        triangles: ``(T, 3)`` int64.
        part_ids: ``(T,)`` uint8, the part nearest each face (see :data:`PART_NAMES`).
        T_world_part: part id → ``(4, 4)`` rigid frame the part's texture is glued to.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    part_ids: np.ndarray
    T_world_part: dict[int, np.ndarray]


# ---- signed distances ---------------------------------------------------------------------------
def smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum ``min(a, b) − h² k / 4`` (``h = max(k − |a − b|, 0) / k``); continuous,
    equal to ``min(a, b)`` where ``|a − b| ≥ k`` and never more than ``k / 4`` below it."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * (k * 0.25)


def _round_cone(p: np.ndarray, a: np.ndarray, b: np.ndarray, r1: float, r2: float) -> np.ndarray:
    """Exact signed distance of the round cone (spheres ``r1`` at ``a``, ``r2`` at ``b``, hull)."""
    ba = b - a
    l2 = float(ba @ ba)
    rr = r1 - r2
    a2 = l2 - rr * rr
    il2 = 1.0 / l2
    pa = p - a
    y = pa @ ba
    z = y - l2
    x2 = np.einsum("ij,ij->i", pa * l2 - np.outer(y, ba), pa * l2 - np.outer(y, ba))
    y2, z2 = y * y * l2, z * z * l2
    k = np.sign(rr) * rr * rr * x2
    far_b = np.sign(z) * a2 * z2 > k
    far_a = np.sign(y) * a2 * y2 < k
    side = (np.sqrt(np.maximum(x2 * a2 * il2, 0.0)) + y * rr) * il2 - r1
    return np.where(
        far_b, np.sqrt(x2 + z2) * il2 - r2, np.where(far_a, np.sqrt(x2 + y2) * il2 - r1, side)
    )


def _ellipsoid(p: np.ndarray, c: np.ndarray, R: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Approximate signed distance of the ellipsoid with centre ``c``, axes the columns of ``R``,
    semi-axes ``s`` (exact on the surface and along the axes, a bound of the right sign elsewhere)."""
    q = (p - c) @ R
    k0 = np.linalg.norm(q / s, axis=1)
    k1 = np.maximum(np.linalg.norm(q / (s * s), axis=1), 1e-9)
    return k0 * (k0 - 1.0) / k1


@dataclasses.dataclass(frozen=True)
class _Prim:
    part: int
    kind: str  # "cone" or "ellipsoid"
    args: tuple
    lo: np.ndarray  # world AABB of the shape
    hi: np.ndarray

    def distance(self, p: np.ndarray) -> np.ndarray:
        return _round_cone(p, *self.args) if self.kind == "cone" else _ellipsoid(p, *self.args)


def _cone(part: int, a: np.ndarray, b: np.ndarray, r1: float, r2: float) -> _Prim:
    r = max(r1, r2)
    return _Prim(part, "cone", (a, b, r1, r2), np.minimum(a, b) - r, np.maximum(a, b) + r)


def _ell(part: int, c: np.ndarray, R: np.ndarray, s: tuple[float, ...]) -> _Prim:
    s = np.asarray(s, dtype=np.float64)
    ext = np.sqrt(((R * s) ** 2).sum(axis=1))  # half extents of the ellipsoid's AABB
    return _Prim(part, "ellipsoid", (c, R, s), c - ext, c + ext)


def _primitives(j: UpperBodyJoints, f: int, body: UpperBodySizes) -> list[list[_Prim]]:
    """Frame ``f``'s shapes, grouped: ``[torso pieces, R upper, R fore, R hand, L upper, …]``."""
    T = j.T_world_thorax[f]
    R_wt, t = T[:3, :3], T[:3, 3]

    def w(p: tuple[float, float, float]) -> np.ndarray:
        return R_wt @ np.asarray(p, dtype=np.float64) + t

    to, hd = body.torso, body.head
    gz = np.array([0.0, 0.0, to.girdle_half_length_mm])
    g0, g1 = np.asarray(to.girdle_centre_mm) - gz, np.asarray(to.girdle_centre_mm) + gz
    torso = [
        _ell(1, w(to.chest_centre_mm), R_wt, to.chest_semi_axes_mm),
        _ell(1, w(to.abdomen_centre_mm), R_wt, to.abdomen_semi_axes_mm),
        _cone(1, w(tuple(g0)), w(tuple(g1)), to.girdle_radius_mm, to.girdle_radius_mm),
        _cone(1, w(hd.neck_base_mm), w(hd.neck_top_mm), hd.neck_radius_mm, hd.neck_radius_mm),
        _ell(1, w(hd.head_centre_mm), R_wt, hd.head_semi_axes_mm),
    ]
    groups = [torso]
    ua, fa, h = body.upper_arm, body.forearm, body.hand
    for side in ARM_SIDES:
        a = j.arm(side)
        up, fo, ha = _ARM_IDS[side]
        groups.append(
            [_cone(up, a.shoulder_mm[f], a.elbow_mm[f], ua.proximal_radius_mm, ua.distal_radius_mm)]
        )
        groups.append(
            [_cone(fo, a.elbow_mm[f], a.wrist_mm[f], fa.proximal_radius_mm, fa.distal_radius_mm)]
        )
        groups.append(
            [
                _ell(ha, a.hand_mm[f], a.R_world_hand[f], h.semi_axes_mm),
                _cone(
                    ha, a.thumb_base_mm[f], a.thumb_tip_mm[f], h.thumb_radius_mm, h.thumb_radius_mm
                ),
            ]
        )
    return groups


def _part_frames(j: UpperBodyJoints, f: int) -> dict[int, np.ndarray]:
    """Part id → ``(4, 4)`` frame the part's texture and displacement are glued to."""

    def T(R: np.ndarray, o: np.ndarray) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = R, o
        return out

    frames = {1: j.T_world_thorax[f].copy()}
    for side in ARM_SIDES:
        a = j.arm(side)
        up, fo, ha = _ARM_IDS[side]
        frames[up] = T(a.R_world_upper[f], a.shoulder_mm[f])
        frames[fo] = T(a.R_world_fore[f], a.elbow_mm[f])
        frames[ha] = T(a.R_world_hand[f], a.wrist_mm[f])
    return frames


def _noise_params(seed: int, part: int, band: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(part), 0xC107])
    n = 8
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lam = np.exp(rng.uniform(np.log(band[0]), np.log(band[1]), size=(n, 1)))
    return (2 * np.pi / lam) * d, rng.uniform(0, 2 * np.pi, size=n)


class _Field:
    """The body's signed distance for one frame, per part and blended."""

    def __init__(self, pose: UpperBodyPose, body: UpperBodySizes, cfg: SoftBodyConfig, f: int):
        j = forward_kinematics(pose[[f]], body)
        self.groups = _primitives(j, 0, body)
        self.frames = _part_frames(j, 0)
        self.cfg = cfg
        pad = cfg.blend_mm + 4.0 * cfg.noise_mm + 3.0 * cfg.grid_mm
        self.pad = pad
        self.noise = {
            part: _noise_params(cfg.noise_seed, part, tuple(cfg.noise_wavelength_mm))
            for part in self.frames
        }

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        prims = [p for g in self.groups for p in g]
        lo = np.min([p.lo for p in prims], axis=0) - self.pad
        hi = np.max([p.hi for p in prims], axis=0) + self.pad
        return lo, hi

    def parts(self, p: np.ndarray) -> np.ndarray:
        """``(8, N)`` per-group distances (torso, R upper, R fore, R hand, L …), displaced."""
        out = np.full((len(self.groups), len(p)), _FAR)
        for gi, group in enumerate(self.groups):
            part = group[0].part
            for prim in group:
                lo, hi = prim.lo - self.pad, prim.hi + self.pad
                inside = (p[:, 0] >= lo[0]) & (p[:, 0] <= hi[0])
                for ax in (1, 2):
                    inside &= (p[:, ax] >= lo[ax]) & (p[:, ax] <= hi[ax])
                m = np.flatnonzero(inside)
                if m.size:
                    d = prim.distance(p[m])
                    k = self.cfg.blend_mm if part == 1 else 0.5 * self.cfg.blend_mm
                    out[gi, m] = smooth_min(out[gi, m], d, k)
            if self.cfg.noise_mm > 0:
                m = np.flatnonzero(out[gi] < self.pad)
                if m.size:
                    T = self.frames[part]
                    local = (p[m] - T[:3, 3]) @ T[:3, :3]
                    kv, ph = self.noise[part]
                    n = np.sin(local @ kv.T + ph).sum(axis=1) * np.sqrt(2.0 / len(ph))
                    out[gi, m] -= self.cfg.noise_mm * n
        return out

    def value(self, p: np.ndarray) -> np.ndarray:
        """``(N,)`` blended signed distance, mm."""
        d = self.parts(p)
        k = self.cfg.blend_mm
        torso, pieces = d[0], [d[0]]
        for s in (0, 3):  # right arm rows 1..3, left arm rows 4..6
            up, fo, ha = d[1 + s], d[2 + s], d[3 + s]
            pieces += [smooth_min(torso, up, k), smooth_min(up, fo, k), smooth_min(fo, ha, k)]
        return np.min(pieces, axis=0)


def _active_cells(field: _Field, lo: np.ndarray, h: float, n_cells: np.ndarray) -> np.ndarray:
    """``(K, 3)`` integer indices of the grid cells the zero level set may cross: blocks of
    :data:`_BLOCK` cells, then of 2, are kept where ``|sdf(centre)|`` is below the Lipschitz
    bound over the block (plus one cell, so the corners of a kept cell agree in sign elsewhere)."""
    nb = n_cells // _BLOCK
    pos = np.stack(np.meshgrid(*[np.arange(n) for n in nb], indexing="ij"), -1).reshape(-1, 3)
    pos = pos * _BLOCK
    for size in (_BLOCK, 2):
        d = field.value(lo + (pos + size / 2.0) * h)
        pos = pos[np.abs(d) < _LIPSCHITZ * (np.sqrt(3.0) * size * h / 2.0 + h)]
        step = size // 4 if size > 2 else 1
        k = size // step
        sub = np.stack(np.meshgrid(*[np.arange(k) * step] * 3, indexing="ij"), -1).reshape(-1, 3)
        pos = (pos[:, None, :] + sub[None]).reshape(-1, 3)
    return pos


def body_sdf(
    points_mm: np.ndarray, pose: UpperBodyPose, body: UpperBodySizes, cfg: SoftBodyConfig
) -> np.ndarray:
    """Blended signed distance ``(N,)`` (mm, negative inside) of frame 0 of ``pose`` at world points ``(N, 3)``."""
    return _Field(pose, body, cfg, 0).value(np.asarray(points_mm, dtype=np.float64).reshape(-1, 3))


def body_mesh(
    pose: UpperBodyPose, body: UpperBodySizes, cfg: SoftBodyConfig, frame: int = 0
) -> BodyMesh:
    """Mesh the blended surface of ``pose``'s frame ``frame`` (world mm), faces labelled by part."""
    from skimage.measure import marching_cubes

    field = _Field(pose, body, cfg, frame)
    h = cfg.grid_mm
    lo, hi = field.bounds
    n_cells = np.maximum(np.ceil((hi - lo) / h).astype(int), 1)
    n_cells = -(-n_cells // _BLOCK) * _BLOCK
    shape = tuple(n_cells + 1)
    cells = _active_cells(field, lo, h, n_cells)
    if not cells.size:
        raise ValueError("the body surface is empty (no grid cell crosses it)")
    # the exact value at every corner of an active cell; marching cubes visits those cells only
    corners = np.zeros(shape, dtype=bool)
    corners[cells[:, 0], cells[:, 1], cells[:, 2]] = True
    mask = np.zeros(shape, dtype=bool)  # skimage visits the cell ending at each True sample
    mask[1:, 1:, 1:] = corners[:-1, :-1, :-1]
    corners[1:] |= corners[:-1].copy()
    corners[:, 1:] |= corners[:, :-1].copy()
    corners[:, :, 1:] |= corners[:, :, :-1].copy()
    vol = np.full(shape, _FAR, dtype=np.float32)
    vol[corners] = field.value(lo + np.argwhere(corners) * h)
    verts, faces, _, _ = marching_cubes(vol, level=0.0, spacing=(h, h, h), mask=mask)
    verts = verts.astype(np.float64) + lo
    faces = faces.astype(np.int64)
    centroids = verts[faces].mean(axis=1)
    ids = np.array([1, 2, 3, 4, 5, 6, 7], dtype=np.uint8)
    part_ids = ids[np.argmin(field.parts(centroids), axis=0)]
    return BodyMesh(verts, faces, part_ids, field.frames)
