# size: the fast path must stay bit-identical to the reference renderer beside it (tested).
"""Headless CPU renderer: textured primitives seen by a calibrated rig (open3d ray casting).

A scene is a list of :class:`Primitive` (capsules, ellipsoids, spheres, boxes) in world
millimetres, plus an optional textured background (a back wall and a floor). Each camera of a
:class:`armtrack.tracker.sensing.cameras.Rig` casts one ray per pixel centre (through its lens distortion, see
:meth:`Camera.rays`) into an ``open3d.t.geometry.RaycastingScene``; the first hit gives

* ``depth_mm``: z-depth along the camera's optical axis in mm (OpenCV camera frame: x right,
  y down, z forward), **0 where a ray hits nothing** (the same convention as the depth PNGs);
* ``part_id``: the hit primitive's ``part_id`` (1 torso, 2 upper arm, 3 forearm, 4 hand), 0 for the
  background and for no hit;
* ``rgb``: a procedural *solid* texture evaluated at the hit point in the primitive's own frame
  (so the pattern is glued to the part and moves with it; two cameras see the same colours at the
  same surface point, which is what stereo matches), times Lambertian shading from a fixed
  directional light plus ambient light (view independent, so both cameras of a pair agree).

The texture is a sum of random-phase sinusoids with wavelengths of a few centimetres (features of
roughly 5–15 px at 2 m with the default rig): band limited, so PNGs stay small, yet with enough
detail everywhere for block matching. Everything is deterministic for a given ``seed`` (sensor
noise) and ``texture_seed`` (patterns).

Speed: the background is static, so each camera's view of it alone (depth, labels, shaded colour)
is rendered once and cached per camera and :class:`BackgroundConfig`. Per frame, the scene (all
primitives, then the background, exactly as a plain render builds it) is ray cast only for the
pixels whose rays can reach a primitive: each primitive is bounded by ellipsoids or a segment
grown by 1 mm, projected through the optical centre and tested against every pixel's actual ray
(so lens distortion is accounted for); only the rays that hit a primitive are shaded and pasted over
the cached background, before blur and noise. Cameras are rendered in parallel threads. The
result equals the plain one-ray-per-pixel render (``_render_views_reference``) bit for bit.

Example:
    >>> from armtrack.tracker.sensing.cameras import Camera, Rig
    >>> rig = Rig((Camera.look_at("c", (0, 2000, 0), (0, 0, 0), fx=100.0, width=32, height=24),))
    >>> ball = Primitive("ball", 4, "sphere", np.eye(4), (100.0,), texture_seed=1)
    >>> view = render_views([ball], rig, background=BackgroundConfig(enabled=False))["c"]
    >>> view.rgb.shape, int(view.part_id[12, 16]), int(view.part_id[0, 0])
    ((24, 32, 3), 4, 0)
    >>> 1900.0 < float(view.depth_mm[12, 16]) < 1902.0
    True
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import logging
import os
import threading
from collections.abc import Sequence
from typing import Literal

import cv2
import numpy as np
import open3d as o3d
from pydantic.dataclasses import dataclass as pydantic_dataclass

from armtrack.config import STRICT_FINITE
from armtrack.tracker.sensing.cameras import Camera, Rig

__all__ = [
    "BACKGROUND_ID",
    "BackgroundConfig",
    "Light",
    "MeshPart",
    "Primitive",
    "View",
    "primitive_mesh",
    "render_views",
    "solid_texture",
]

log = logging.getLogger(__name__)

#: ``part_id`` of the background (wall, floor) and of pixels that hit nothing.
BACKGROUND_ID = 0

PrimitiveKind = Literal["capsule", "ellipsoid", "sphere", "box"]


@dataclasses.dataclass(frozen=True, eq=False)
class Primitive:
    """One rigid, textured shape of the scene.

    Attributes:
        name: e.g. ``"upper_arm"``.
        part_id: 1 torso, 2 upper arm, 3 forearm, 4 hand (0 is the background); written to label maps.
        kind: ``"capsule"``, ``"ellipsoid"``, ``"sphere"`` or ``"box"``.
        T_world_prim: (4, 4) primitive frame → world, mm.
        size: mm. capsule ``(radius, length)``: the axis runs along local +x from the origin to
            ``(length, 0, 0)``, hemispherical caps of ``radius`` at both ends; ellipsoid ``(a, b, c)``
            semi-axes along local x, y, z; sphere ``(r,)``; box ``(sx, sy, sz)`` full sizes, centred.
        texture_seed: seed of the procedural texture fixed to the part (it moves with it).
    """

    name: str
    part_id: int
    kind: PrimitiveKind
    T_world_prim: np.ndarray
    size: tuple[float, ...]
    texture_seed: int = 0

    def __post_init__(self) -> None:
        n = {"capsule": 2, "ellipsoid": 3, "sphere": 1, "box": 3}
        if self.kind not in n:
            raise ValueError(
                f"Primitive {self.name!r}: kind must be one of {sorted(n)}, got {self.kind!r}"
            )
        size = tuple(float(s) for s in np.asarray(self.size, dtype=np.float64).reshape(-1))
        if len(size) != n[self.kind] or not all(np.isfinite(s) and s > 0 for s in size):
            raise ValueError(
                f"Primitive {self.name!r}: a {self.kind} needs {n[self.kind]} positive sizes in mm, got {self.size!r}"
            )
        if not 0 <= int(self.part_id) <= 255:
            raise ValueError(
                f"Primitive {self.name!r}: part_id must be in 0..255 (uint8 labels), got {self.part_id}"
            )
        T = np.asarray(self.T_world_prim, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(
                f"Primitive {self.name!r}: T_world_prim must be a finite (4, 4) matrix, got shape {T.shape}"
            )
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
            raise ValueError(
                f"Primitive {self.name!r}: T_world_prim must be rigid (its rotation is not orthonormal)"
            )
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "T_world_prim", T)
        object.__setattr__(self, "part_id", int(self.part_id))


@dataclasses.dataclass(frozen=True, eq=False)
class MeshPart:
    """A triangle mesh drawn as one part (e.g. one part of a blended body surface).

    Attributes:
        name: e.g. ``"right_forearm"``.
        part_id: label of its pixels, 0..255.
        vertices: (V, 3) world mm; triangles: (T, 3) vertex indices.
        T_world_prim: (4, 4) rigid frame the part's solid texture is glued to (it moves with it).
        texture_seed: seed of the procedural texture.
    """

    name: str
    part_id: int
    vertices: np.ndarray
    triangles: np.ndarray
    T_world_prim: np.ndarray
    texture_seed: int = 0
    kind: str = "mesh"

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        t = np.asarray(self.triangles, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or not np.isfinite(v).all():
            raise ValueError(
                f"MeshPart {self.name!r}: vertices must be finite (V, 3), got {v.shape}"
            )
        if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0 or t.min() < 0 or t.max() >= len(v):
            raise ValueError(
                f"MeshPart {self.name!r}: triangles must be (T, 3) indices into the {len(v)} vertices"
            )
        T = np.asarray(self.T_world_prim, dtype=np.float64)
        R = T[:3, :3] if T.shape == (4, 4) else np.zeros((3, 3))
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
            raise ValueError(
                f"MeshPart {self.name!r}: T_world_prim must be a rigid (4, 4) transform"
            )
        if not 0 <= int(self.part_id) <= 255:
            raise ValueError(
                f"MeshPart {self.name!r}: part_id must be in 0..255, got {self.part_id}"
            )
        for k, a in (("vertices", v), ("triangles", t), ("T_world_prim", T)):
            object.__setattr__(self, k, a)
        object.__setattr__(self, "part_id", int(self.part_id))


@dataclasses.dataclass(frozen=True)
class Light:
    """A directional light plus ambient light: shade = ambient + diffuse · max(n · direction, 0).

    Attributes:
        direction: (3,) world unit vector toward the light.
        ambient, diffuse: weights (the image saturates where their sum times the albedo exceeds 1).
    """

    direction: tuple[float, float, float]
    ambient: float = 0.45
    diffuse: float = 0.55


@dataclasses.dataclass(frozen=True, eq=False)
class View:
    """One rendered camera image.

    Attributes:
        rgb: (H, W, 3) uint8 colour image.
        depth_mm: (H, W) float32 z-depth along the optical axis in mm; 0 where no surface was hit.
        part_id: (H, W) uint8 part labels (0 = background or nothing).
    """

    rgb: np.ndarray
    depth_mm: np.ndarray
    part_id: np.ndarray


@pydantic_dataclass(config=STRICT_FINITE)
class BackgroundConfig:
    """The static textured background: a back wall behind the subject and a floor."""

    enabled: bool = True
    """Draw the wall and the floor (off: rays that miss every primitive stay empty and grey)."""
    wall_y_mm: float = -800.0
    """The back wall is the plane ``y = wall_y_mm`` (the subject faces +Y, so it stands behind them)."""
    floor_z_mm: float = -1400.0
    """The floor is the plane ``z = floor_z_mm``."""
    half_width_mm: float = 6000.0
    """Half extent of both planes along world x (and of the floor toward +y)."""
    height_mm: float = 4000.0
    """Height of the wall above the floor."""
    texture_seed: int = 1000
    """Seed of the wall texture (the floor uses ``texture_seed + 1``)."""
    grey_level: int = 90
    """Colour (0–255, grey) of pixels that hit nothing."""
    wavelength_mm: tuple[float, float] = (40.0, 160.0)
    """Wavelength band of the background texture in mm (somewhat coarser than the parts': it is
    farther away). Much coarser bands leave the matcher too little detail and produce floating
    mismatches in the stereo clouds."""
    levels: int = 4
    """The background texture is posterised into this many levels (flat patches with sharp edges,
    looked up nearest-texel), so mostly-background images compress better as PNG; 0 = smooth."""

    def __post_init__(self) -> None:
        if self.levels == 1 or self.levels < 0:
            raise ValueError(f"levels must be 0 (smooth) or ≥ 2, got {self.levels}")
        lo, hi = self.wavelength_mm
        if not 0 < lo <= hi:
            raise ValueError(
                f"wavelength_mm must be (low, high) with 0 < low ≤ high, got {self.wavelength_mm}"
            )


#: Wavelength band of the parts' procedural texture in mm (features of ~5–15 px at 2 m, fx = 800).
TEXTURE_WAVELENGTH_MM = (22.0, 70.0)
_N_WAVES = 16
_BG_TEXEL_MM = 4.0
_BG_TILE = 1024  # texels per side of the periodic background tile (4.096 m)
_LIGHT_DIR = np.array([0.3, 0.6, 0.75]) / np.linalg.norm([0.3, 0.6, 0.75])  # toward the light
_AMBIENT = 0.45
_DIFFUSE = 0.55


@functools.lru_cache(maxsize=256)
def _texture_params(
    seed: int, band: tuple[float, float] = TEXTURE_WAVELENGTH_MM, dims: int = 3
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Wave vectors (2, K, dims) in rad/mm, phases (2, K), and two base colours (2, 3) in 0..1."""
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0xA7])
    d = rng.normal(size=(2, _N_WAVES, dims))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    lo, hi = band
    lam = np.exp(rng.uniform(np.log(lo), np.log(hi), size=(2, _N_WAVES, 1)))
    k = (2 * np.pi / lam) * d
    if dims == 2:  # periodic on the background tile: wave vectors on the tile's lattice
        step = 2 * np.pi / (_BG_TILE * _BG_TEXEL_MM)
        k = (
            np.where(
                np.all(np.rint(k / step) == 0, axis=-1, keepdims=True), step, np.rint(k / step)
            )
            * step
        )
    phase = rng.uniform(0, 2 * np.pi, size=(2, _N_WAVES))
    hue = rng.uniform(0, 1)
    base = np.array([_hsv(hue, 0.55, 0.95), _hsv((hue + 0.35) % 1.0, 0.6, 0.55)])
    return k.astype(np.float32), phase.astype(np.float32), base.astype(np.float32)


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    rgb = cv2.cvtColor(np.array([[[h * 180, s * 255, v * 255]]], dtype=np.uint8), cv2.COLOR_HSV2RGB)
    return rgb.reshape(3).astype(np.float64) / 255.0


def solid_texture(points_local: np.ndarray, seed: int) -> np.ndarray:
    """Procedural solid texture (albedo) at points given in the part's own frame.

    Args:
        points_local: (N, 3) points in the primitive frame, mm.
        seed: texture seed.

    Returns:
        (N, 3) float32 albedo in 0..1: a blend of two base colours driven by one band-limited field
        times a brightness modulation from a second one.
    """
    return _texture(np.asarray(points_local, dtype=np.float32), *_texture_params(int(seed)))


def _texture(
    p: np.ndarray, k: np.ndarray, phase: np.ndarray, base: np.ndarray, levels: int = 0
) -> np.ndarray:
    f = [
        np.sin(p @ k[i].T + phase[i]).sum(axis=1) * np.float32(np.sqrt(2.0 / _N_WAVES))
        for i in range(2)
    ]
    mix = np.clip(0.5 + 0.35 * f[0], 0.0, 1.0)[:, None]
    bright = np.clip(0.75 + 0.25 * f[1], 0.35, 1.0)[:, None]
    if levels:  # posterise: flat patches with sharp edges (PNG-friendly, still matchable)
        mix = np.rint(mix * (levels - 1)) / (levels - 1)
        bright = 0.35 + np.rint((bright - 0.35) / 0.65 * (levels - 1)) / (levels - 1) * 0.65
    return ((base[0] * (1 - mix) + base[1] * mix) * bright).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _background_tile(seed: int, band: tuple[float, float], levels: int) -> np.ndarray:
    """(T, T, 3) float32 periodic albedo tile of the background, ``_BG_TEXEL_MM`` per texel."""
    k, phase, base = _texture_params(int(seed), band, 2)
    g = np.arange(_BG_TILE, dtype=np.float32) * _BG_TEXEL_MM
    uu, vv = np.meshgrid(g, g)
    p = np.stack([uu.ravel(), vv.ravel()], axis=1)
    return _texture(p, k.astype(np.float32), phase, base, levels).reshape(_BG_TILE, _BG_TILE, 3)


def _background_texture(uv_mm: np.ndarray, seed: int, bg: BackgroundConfig) -> np.ndarray:
    """Albedo (N, 3) of the background at plane coordinates ``uv_mm`` (N, 2), periodic."""
    tile = _background_tile(seed, tuple(bg.wavelength_mm), int(bg.levels))
    interp = cv2.INTER_NEAREST if bg.levels else cv2.INTER_LINEAR
    n = len(uv_mm)
    cols = 1024
    rows = max(1, -(-n // cols))
    m = np.zeros((rows * cols, 2), dtype=np.float32)
    m[:n] = np.mod(uv_mm / _BG_TEXEL_MM, _BG_TILE)
    m = m.reshape(rows, cols, 2)
    out = cv2.remap(tile, m[..., 0], m[..., 1], interp, borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1, 3)[:n]


# ---- meshes -------------------------------------------------------------------------------------
_SPHERE_RES = 48
_CYL_RES = 64


@functools.lru_cache(maxsize=128)
def _local_mesh(kind: str, size: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    def arrays(m: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.triangles, dtype=np.int64)

    if kind == "sphere":
        return arrays(o3d.geometry.TriangleMesh.create_sphere(size[0], _SPHERE_RES))
    if kind == "ellipsoid":
        v, t = arrays(o3d.geometry.TriangleMesh.create_sphere(1.0, _SPHERE_RES))
        return v * np.asarray(size), t
    if kind == "box":
        v, t = arrays(o3d.geometry.TriangleMesh.create_box(*size))
        return v - np.asarray(size) / 2, t
    # capsule: an open cylinder along +x from 0 to length plus a sphere at each end
    r, length = size
    cv, ct = arrays(o3d.geometry.TriangleMesh.create_cylinder(r, length, _CYL_RES, 4))
    cv = np.stack([cv[:, 2] + length / 2, cv[:, 0], cv[:, 1]], axis=1)  # z axis → x axis
    sv, st = arrays(o3d.geometry.TriangleMesh.create_sphere(r, _CYL_RES // 2))
    verts = [cv, sv, sv + np.array([length, 0.0, 0.0])]
    tris = [ct, st + len(cv), st + len(cv) + len(sv)]
    return np.concatenate(verts), np.concatenate(tris)


def primitive_mesh(prim: Primitive | MeshPart) -> tuple[np.ndarray, np.ndarray]:
    """The primitive's triangle mesh in world mm: ``(vertices (V, 3) float64, triangles (T, 3) int64)``.

    Tessellation is fine enough that the surface deviates from the analytic shape by well under
    1 mm for radii up to ~200 mm. A :class:`MeshPart` is its own mesh.
    """
    if isinstance(prim, MeshPart):
        return prim.vertices, prim.triangles
    v, t = _local_mesh(prim.kind, prim.size)
    T = prim.T_world_prim
    return v @ T[:3, :3].T + T[:3, 3], t


def _background_meshes(bg: BackgroundConfig) -> list[tuple[str, np.ndarray, np.ndarray, int]]:
    x0, x1 = -bg.half_width_mm, bg.half_width_mm
    y0, y1 = bg.wall_y_mm, bg.wall_y_mm + 2 * bg.half_width_mm
    z0, z1 = bg.floor_z_mm, bg.floor_z_mm + bg.height_mm
    quad = np.array([[0, 1, 2], [0, 2, 3]])
    wall = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y0, z1], [x0, y0, z1]])
    floor = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0]])
    return [("wall", wall, quad, bg.texture_seed), ("floor", floor, quad, bg.texture_seed + 1)]


# ---- rendering ----------------------------------------------------------------------------------
#: Geometry record per open3d geometry id: (part id, world→local rotation, translation, texture
#: seed, plane axes of a background plane or ``None`` for a primitive).
_Geom = tuple[int, np.ndarray, np.ndarray, int, tuple[int, int] | None]

_RAY_CACHE: dict[tuple[bytes, ...], tuple[np.ndarray, np.ndarray, o3d.core.Tensor]] = {}


def _camera_key(cam: Camera) -> tuple[bytes, ...]:
    return (
        cam.K.tobytes(),
        cam.dist.tobytes(),
        cam.T_world_cam.tobytes(),
        np.asarray(cam.image_size).tobytes(),
    )


def _world_rays(cam: Camera) -> tuple[np.ndarray, np.ndarray, o3d.core.Tensor]:
    """``(origins (N, 3), directions (N, 3), rays (N, 6) open3d tensor)`` of a camera, cached."""
    key = _camera_key(cam)
    if key not in _RAY_CACHE:
        if len(_RAY_CACHE) > 16:
            _RAY_CACHE.clear()
        o, d = cam.rays()
        o, d = o.reshape(-1, 3), d.reshape(-1, 3)
        _RAY_CACHE[key] = (
            o,
            d,
            o3d.core.Tensor(np.ascontiguousarray(np.concatenate([o, d], axis=1))),
        )
    return _RAY_CACHE[key]


def _check_args(
    prims: Sequence[Primitive | MeshPart],
    rig: Rig,
    background: BackgroundConfig | None,
    noise_sigma: float,
    blur_sigma: float,
    cameras: Sequence[str] | None,
) -> tuple[list[str], BackgroundConfig]:
    if noise_sigma < 0 or blur_sigma < 0:
        raise ValueError(f"noise_sigma and blur_sigma must be ≥ 0, got {noise_sigma}, {blur_sigma}")
    for p in prims:
        if not isinstance(p, Primitive | MeshPart):
            raise TypeError(
                f"prims: expected Primitive or MeshPart objects, got {type(p).__name__}"
            )
    names = list(rig.names if cameras is None else cameras)
    for n in names:
        if n not in rig.names:
            raise ValueError(f"cameras: unknown camera {n!r}; the rig has {list(rig.names)}")
    return names, BackgroundConfig() if background is None else background


def _build_scene(
    prims: Sequence[Primitive | MeshPart], bg: BackgroundConfig
) -> tuple[o3d.t.geometry.RaycastingScene, dict[int, _Geom]]:
    """The ray-casting scene of the primitives (in order) then the background planes."""
    scene = o3d.t.geometry.RaycastingScene()
    geoms: dict[int, _Geom] = {}

    def add(v: np.ndarray, t: np.ndarray) -> int:
        return int(
            scene.add_triangles(
                o3d.core.Tensor(np.ascontiguousarray(v, dtype=np.float32)),
                o3d.core.Tensor(np.ascontiguousarray(t, dtype=np.uint32)),
            )
        )

    for p in prims:
        v, t = primitive_mesh(p)
        R = p.T_world_prim[:3, :3]
        Rl = R.T.astype(np.float32)
        tl = (-R.T @ p.T_world_prim[:3, 3]).astype(np.float32)
        geoms[add(v, t)] = (p.part_id, Rl, tl, p.texture_seed, None)
    if bg.enabled:
        for name, v, t, tex_seed in _background_meshes(bg):
            axes = (0, 2) if name == "wall" else (0, 1)
            geoms[add(v, t)] = (
                BACKGROUND_ID,
                np.eye(3, dtype=np.float32),
                np.zeros(3, np.float32),
                tex_seed,
                axes,
            )
    return scene, geoms


def _shade(
    origin: np.ndarray,
    t_v: np.ndarray,
    d_hit: np.ndarray,
    n: np.ndarray,
    g_hit: np.ndarray,
    geoms: dict[int, _Geom],
    bg: BackgroundConfig,
    chunk: int | None = None,
    light: Light | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Colour (N, 3) float32 in 0..1 and part ids (N,) uint8 of N ray hits (``light``: the
    default light when ``None``).

    Every operation is per hit (row), so shading a subset of the hits gives the same values, and
    so does doing the matrix products ``chunk`` rows at a time (which keeps OpenBLAS on one thread
    and the temporaries in cache; ``None``: all at once).
    """
    step = max(len(t_v), 1) if chunk is None else chunk
    pw = origin + t_v[:, None] * d_hit
    # two-sided Lambertian shading: normals facing away from the camera are flipped
    ambient, diffuse = (_AMBIENT, _DIFFUSE) if light is None else (light.ambient, light.diffuse)
    light_dir = _LIGHT_DIR if light is None else np.asarray(light.direction, dtype=np.float64)
    light = light_dir.astype(np.float32)
    if len(t_v) <= step:
        ndotl = n @ light
    else:
        ndotl = np.concatenate([n[i : i + step] @ light for i in range(0, len(t_v), step)])
    ndotl = np.where(np.einsum("ij,ij->i", n, d_hit) > 0, -ndotl, ndotl)
    shade = ambient + diffuse * np.clip(ndotl, 0.0, 1.0)
    labels = np.zeros(len(t_v), dtype=np.uint8)
    albedo = np.empty((len(t_v), 3), dtype=np.float32)
    for g, (part, Rl, tl, tex, axes) in geoms.items():
        m = np.flatnonzero(g_hit == g)
        if m.size == 0:
            continue
        labels[m] = part
        if axes is None:
            for i in range(0, m.size, step):
                mi = m[i : i + step] if m.size > step else m
                albedo[mi] = solid_texture(pw[mi] @ Rl.T + tl, tex)
        else:
            albedo[m] = _background_texture(pw[m][:, list(axes)], tex, bg)
    return albedo * shade[:, None], labels


def _cast_all(
    scene: o3d.t.geometry.RaycastingScene,
    geoms: dict[int, _Geom],
    cam: Camera,
    bg: BackgroundConfig,
    light: Light | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cast every pixel's ray: ``(image (H, W, 3) float32 in 0..255, depth (H*W,), labels (H*W,))``."""
    origins, dirs, rays = _world_rays(cam)
    H, W = cam.height, cam.width
    hit = scene.cast_rays(rays, nthreads=0)
    t_hit = hit["t_hit"].numpy()
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    valid = np.isfinite(t_hit)
    depth = np.where(valid, t_hit, 0.0).astype(np.float32)
    labels = np.zeros(H * W, dtype=np.uint8)
    color = np.full((H * W, 3), bg.grey_level / 255.0, dtype=np.float32)
    if valid.all():  # the usual case with a background: no gathers needed
        idx = np.arange(H * W)
        d_hit, n, t_v = dirs, hit["primitive_normals"].numpy(), t_hit
    else:
        idx = np.flatnonzero(valid)
        d_hit, n, t_v = dirs[idx], hit["primitive_normals"].numpy()[idx], t_hit[idx]
    color[idx], labels[idx] = _shade(origins[0], t_v, d_hit, n, gid[idx], geoms, bg, light=light)
    img = (color.reshape(H, W, 3) * 255.0).astype(np.float32)
    return img, depth, labels


def _sensor(
    img: np.ndarray, blur_sigma: float, noise_sigma: float, seed: int, cam_index: int
) -> np.ndarray:
    """Blur, add noise to (in place) and quantise a float (H, W, 3) image; returns it as uint8."""
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
    if noise_sigma > 0:
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, cam_index, 0x5E])
        img += rng.normal(0.0, noise_sigma, size=img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _render_views_reference(
    prims: Sequence[Primitive | MeshPart],
    rig: Rig,
    *,
    background: BackgroundConfig | None = None,
    noise_sigma: float = 0.0,
    blur_sigma: float = 0.0,
    seed: int = 0,
    cameras: Sequence[str] | None = None,
) -> dict[str, View]:
    """:func:`render_views` the slow, plain way: one ray per pixel into the whole scene, every
    pixel shaded, nothing cached but the rays. Kept as the reference the fast path is tested and
    benchmarked against."""
    names, bg = _check_args(prims, rig, background, noise_sigma, blur_sigma, cameras)
    scene, geoms = _build_scene(prims, bg)
    out: dict[str, View] = {}
    for name in names:
        cam = rig[name]
        img, depth, labels = _cast_all(scene, geoms, cam, bg)
        rgb = _sensor(img, blur_sigma, noise_sigma, seed, rig.names.index(name))
        H, W = cam.height, cam.width
        out[name] = View(rgb=rgb, depth_mm=depth.reshape(H, W), part_id=labels.reshape(H, W))
    return out


# ---- fast path: a cached static background, rays cast only where the body can be -------------
_CHUNK = 2048  # hits shaded per step (see _shade)
_CACHE_SIZE = 8  # cameras kept in each cache (two rigs of 4)
_CULL_PAD_MM = 1.0  # culling shapes are grown by this much (float32 meshes and rays, round-off)
#: Threads rendering cameras side by side (numpy and open3d release the GIL).
_WORKERS = max(1, min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1))


@dataclasses.dataclass(frozen=True)
class _CamCache:
    """Per camera: the rays as one array, and their camera-frame slopes for culling."""

    rays: np.ndarray  # (H*W, 6) float32: origin, direction (the rays cast)
    x: np.ndarray  # (H, W) float64: x / z of each ray in the camera frame
    y: np.ndarray  # (H, W) float64: y / z
    col_lo: np.ndarray  # (W,) min over rows of x, per column
    col_hi: np.ndarray
    row_lo: np.ndarray  # (H,) min over columns of y, per row
    row_hi: np.ndarray


@dataclasses.dataclass(frozen=True)
class _BackgroundView:
    """One camera's render of the background alone (read-only arrays)."""

    img: np.ndarray  # (H, W, 3) float32, 0..255, before the sensor model
    rgb: np.ndarray  # (H, W, 3) uint8: ``img`` quantised (no blur, no noise)
    depth: np.ndarray  # (H*W,) float32, 0 = no hit
    labels: np.ndarray  # (H*W,) uint8 (all background)


_CAM_CACHE: dict[tuple[bytes, ...], _CamCache] = {}
_BG_CACHE: dict[tuple[object, ...], _BackgroundView] = {}
_CACHE_LOCK = threading.Lock()


def _cache_put(cache: dict, key: object, value: object) -> None:  # type: ignore[type-arg]
    with _CACHE_LOCK:
        while len(cache) >= _CACHE_SIZE:
            cache.pop(next(iter(cache)))
        cache[key] = value


def _cam_cache(cam: Camera) -> _CamCache:
    key = _camera_key(cam)
    c = _CAM_CACHE.get(key)
    if c is None:
        origins, dirs, _ = _world_rays(cam)
        d_cam = dirs.astype(np.float64) @ cam.T_world_cam[:3, :3]  # the cast rays, camera frame
        H, W = cam.height, cam.width
        x = (d_cam[:, 0] / d_cam[:, 2]).reshape(H, W)
        y = (d_cam[:, 1] / d_cam[:, 2]).reshape(H, W)
        rays = np.ascontiguousarray(np.concatenate([origins, dirs], axis=1))
        c = _CamCache(rays, x, y, x.min(axis=0), x.max(axis=0), y.min(axis=1), y.max(axis=1))
        for a in (c.rays, c.x, c.y):
            a.setflags(write=False)
        _cache_put(_CAM_CACHE, key, c)
    return c


def _background_view(
    cam: Camera, bg: BackgroundConfig, light: Light | None = None
) -> _BackgroundView:
    """The background (wall and floor, or nothing) as ``cam`` sees it without any primitive, cached
    per camera and background config: what the full render gives wherever no primitive is.
    Under another ``light`` the cached view is re-shaded per plane (equal up to float rounding)."""
    if light is not None:
        return _relit_background(cam, bg, light, _background_view(cam, bg))
    key = (_camera_key(cam), *(getattr(bg, f.name) for f in dataclasses.fields(bg)))
    v = _BG_CACHE.get(key)
    if v is None:
        scene, geoms = _build_scene([], bg)
        img, depth, labels = _cast_all(scene, geoms, cam, bg)
        v = _BackgroundView(img, np.clip(np.rint(img), 0, 255).astype(np.uint8), depth, labels)
        for a in (v.img, v.rgb, v.depth, v.labels):
            a.setflags(write=False)
        _cache_put(_BG_CACHE, key, v)
    return v


def _relit_background(
    cam: Camera, bg: BackgroundConfig, light: Light, base: _BackgroundView
) -> _BackgroundView:
    """``base`` (shaded by the default light) re-shaded by ``light``: the wall and the floor are
    planes, so each one's shade is a constant factor."""
    origins, dirs, _ = _world_rays(cam)
    hit = base.depth > 0
    p = origins + base.depth[:, None] * dirs
    wall = np.abs(p[:, 1] - bg.wall_y_mm) < np.abs(p[:, 2] - bg.floor_z_mm)
    n = np.where(wall[:, None], np.float32([0, 1, 0]), np.float32([0, 0, 1]))
    facing = np.where(np.einsum("ij,ij->i", n, dirs) > 0, -1.0, 1.0)

    def shade(direction: np.ndarray, ambient: float, diffuse: float) -> np.ndarray:
        return ambient + diffuse * np.clip(facing * (n @ direction), 0.0, 1.0)

    old = shade(_LIGHT_DIR, _AMBIENT, _DIFFUSE)
    new = shade(np.asarray(light.direction, dtype=np.float64), light.ambient, light.diffuse)
    factor = np.where(hit, new / np.maximum(old, 1e-6), 1.0).astype(np.float32)
    img = base.img * factor.reshape(cam.height, cam.width, 1)
    rgb = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return _BackgroundView(img, rgb, base.depth, base.labels)


def _bounds(prim: Primitive | MeshPart) -> list[tuple[np.ndarray, np.ndarray]]:
    """Ellipsoids ``(centre (3,), A (3, 3))``, i.e. ``{centre + A u : |u| ≤ 1}``, in world mm, grown by
    ``_CULL_PAD_MM``, whose union's convex hull contains the primitive's mesh (the shapes are
    convex and every mesh vertex lies on the analytic surface). A :class:`MeshPart`: the ellipsoid
    through the corners of its bounding box."""
    if isinstance(prim, MeshPart):
        lo, hi = prim.vertices.min(axis=0), prim.vertices.max(axis=0)
        return [((lo + hi) / 2, np.diag(np.sqrt(3.0) * (hi - lo) / 2 + _CULL_PAD_MM))]
    T = prim.T_world_prim
    R, c = T[:3, :3], T[:3, 3]
    s = np.asarray(prim.size)
    if prim.kind == "sphere":
        return [(c, np.eye(3) * (s[0] + _CULL_PAD_MM))]
    if prim.kind == "ellipsoid":
        return [(c, R * (s + _CULL_PAD_MM))]
    if prim.kind == "box":  # its corners lie on the ellipsoid with semi-axes √3 · half sizes
        return [(c, R * (np.sqrt(3.0) * s / 2 + _CULL_PAD_MM))]
    r, length = s
    e = np.eye(3) * (r + _CULL_PAD_MM)
    return [(c, e), (c + R[:, 0] * length, e)]  # a capsule: the convex hull of its end balls


def _slope_range(c: np.ndarray, P: np.ndarray, i: int) -> tuple[float, float]:
    """Min and max of ``X_i / Z`` over the camera-frame ellipsoid ``{c + A u : |u| ≤ 1}``,
    ``P = A Aᵀ``, which must lie in front of the camera (``c_z² > P_zz``, ``c_z > 0``).

    The tangent planes ``X_i = s Z`` through the optical centre solve
    ``(c_i − s c_z)² = P_ii − 2 s P_iz + s² P_zz``.
    """
    a = c[2] ** 2 - P[2, 2]
    b = c[i] * c[2] - P[i, 2]
    r = np.sqrt(max(b * b - a * (c[i] ** 2 - P[i, i]), 0.0))
    return (b - r) / a, (b + r) / a


def _meets_ellipsoid(x: np.ndarray, y: np.ndarray, c: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Whether the lines through the optical centre along ``(x, y, 1)`` meet the camera-frame
    ellipsoid ``{c + A u : |u| ≤ 1}``.

    With ``Q = (A Aᵀ)⁻¹`` the line ``t v`` meets it iff ``(vᵀQc)² ≥ vᵀQv (cᵀQc − 1)``, i.e.
    ``vᵀ G v ≤ 0`` for ``G = (cᵀQc − 1) Q − (Qc)(Qc)ᵀ``: the ellipsoid's outline is a conic.
    """
    Q = np.linalg.inv(A @ A.T)
    b = Q @ c
    G = (c @ b - 1.0) * Q - np.outer(b, b)
    return (
        x * (G[0, 0] * x + 2 * G[0, 1] * y + 2 * G[0, 2]) + y * (G[1, 1] * y + 2 * G[1, 2])
        <= -G[2, 2]
    )


def _near_segment(
    x: np.ndarray, y: np.ndarray, p0: np.ndarray, p1: np.ndarray, r: float
) -> np.ndarray:
    """Whether the lines through the optical centre along ``v = (x, y, 1)`` pass within ``r`` of the
    camera-frame segment ``p0``–``p1``: ``min over s ∈ [0, L]`` of
    ``(|p0 + s a|² |v|² − ((p0 + s a)·v)²) / |v|²`` against ``r²`` (``a`` the unit axis)."""
    length = float(np.linalg.norm(p1 - p0))
    a = (p1 - p0) / length
    pa, pp = float(p0 @ a), float(p0 @ p0)
    vv = x * x + y * y + 1.0
    av = a[0] * x + a[1] * y + a[2]
    pv = p0[0] * x + p0[1] * y + p0[2]
    s = np.clip((av * pv - pa * vv) / np.maximum(vv - av * av, 1e-12 * vv), 0.0, length)
    return (pp + s * (2 * pa + s) - r * r) * vv <= (pv + s * av) ** 2


def _body_pixels(
    prims: Sequence[Primitive | MeshPart], cam: Camera, cc: _CamCache
) -> np.ndarray | None:
    """Sorted flat indices of the pixels whose rays may hit a primitive (a superset), or ``None``
    for "maybe all" (a primitive reaches behind the camera)."""
    R, o = cam.T_world_cam[:3, :3], cam.T_world_cam[:3, 3]
    mask = np.zeros((cam.height, cam.width), dtype=bool)
    for p in prims:
        ells = [((c - o) @ R, R.T @ A) for c, A in _bounds(p)]  # camera frame
        Ps = [A @ A.T for _, A in ells]
        z_half = [np.sqrt(P[2, 2]) for P in Ps]
        if all(c[2] + h < 0 for (c, _), h in zip(ells, z_half, strict=True)):
            continue  # wholly behind the camera: rays only hit at z = t ≥ 0
        if not all(c[2] - h > 1e-3 * c[2] for (c, _), h in zip(ells, z_half, strict=True)):
            return None
        box = [np.inf, -np.inf, np.inf, -np.inf]  # slopes: x lo, hi, y lo, hi
        for (c, _), P in zip(ells, Ps, strict=True):
            (x0, x1), (y0, y1) = _slope_range(c, P, 0), _slope_range(c, P, 1)
            box = [min(box[0], x0), max(box[1], x1), min(box[2], y0), max(box[3], y1)]
        cols = np.flatnonzero((cc.col_hi >= box[0]) & (cc.col_lo <= box[1]))
        rows = np.flatnonzero((cc.row_hi >= box[2]) & (cc.row_lo <= box[3]))
        if cols.size == 0 or rows.size == 0:
            continue  # wholly outside the image
        win = np.s_[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
        x, y = cc.x[win], cc.y[win]
        if p.kind == "capsule":
            hit = _near_segment(x, y, ells[0][0], ells[1][0], p.size[0] + _CULL_PAD_MM)
        else:
            hit = _meets_ellipsoid(x, y, *ells[0])
        mask[win] |= hit
    return np.flatnonzero(mask)


def _render_camera(
    scene: o3d.t.geometry.RaycastingScene,
    geoms: dict[int, _Geom],
    prims: Sequence[Primitive | MeshPart],
    cam: Camera,
    cc: _CamCache,
    back: _BackgroundView,
    bg: BackgroundConfig,
    sensor: tuple[float, float, int, int],
    light: Light | None = None,
) -> tuple[View, int]:
    """One camera: cast the rays that may hit a primitive, paste the primitives' hits over the cached
    background. Returns the view and the number of rays cast."""
    H, W = cam.height, cam.width
    sel = _body_pixels(prims, cam, cc) if prims else np.zeros(0, dtype=np.int64)
    if sel is None:
        sel = np.arange(H * W)
    depth, labels = back.depth.copy(), back.labels.copy()
    j, color = sel[:0], np.zeros((0, 3), dtype=np.float32)
    if sel.size:
        hit = scene.cast_rays(o3d.core.Tensor.from_numpy(cc.rays[sel]), nthreads=0)
        t_hit = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy().astype(np.int64)
        body = np.isfinite(t_hit)
        is_prim = np.zeros(max(geoms) + 1, dtype=bool)  # per geometry id
        is_prim[[g for g, rec in geoms.items() if rec[4] is None]] = True
        body[body] = is_prim[gid[body]]
        j = sel[body]
        if j.size:  # wherever a ray hits the background, the cached background is that hit
            t_v = t_hit[body]
            n = hit["primitive_normals"].numpy()[body]
            color, part = _shade(
                cc.rays[0, :3], t_v, cc.rays[j, 3:], n, gid[body], geoms, bg, _CHUNK, light
            )
            depth[j] = t_v
            labels[j] = part
    blur_sigma, noise_sigma, seed, cam_index = sensor
    if blur_sigma > 0 or noise_sigma > 0:
        img = back.img.copy()
        img.reshape(-1, 3)[j] = color * 255.0
        rgb = _sensor(img, blur_sigma, noise_sigma, seed, cam_index)
    else:  # only the primitives' pixels need quantising
        rgb = back.rgb.copy()
        rgb.reshape(-1, 3)[j] = np.clip(np.rint(color * 255.0), 0, 255).astype(np.uint8)
    return View(rgb=rgb, depth_mm=depth.reshape(H, W), part_id=labels.reshape(H, W)), sel.size


def render_views(
    prims: Sequence[Primitive | MeshPart],
    rig: Rig,
    *,
    background: BackgroundConfig | None = None,
    noise_sigma: float = 0.0,
    blur_sigma: float = 0.0,
    seed: int = 0,
    cameras: Sequence[str] | None = None,
    light: Light | None = None,
) -> dict[str, View]:
    """Render every camera (or ``cameras``) of ``rig`` looking at ``prims``.

    Args:
        prims: the primitives, world mm.
        rig: the calibrated cameras.
        background: wall and floor; ``None`` means the default :class:`BackgroundConfig`.
        noise_sigma: standard deviation of additive Gaussian sensor noise, in 8-bit grey levels.
        blur_sigma: Gaussian blur (optics) in pixels, applied before the noise; 0 = none.
        seed: seed of the sensor noise (different per camera, the same for the same seed).
        cameras: names of the cameras to render (default: all, in rig order).
        light: the light of this render (default: the fixed default light).

    Returns:
        ``{camera name: View}``.

    Raises:
        ValueError: an unknown camera name or negative noise/blur.
        TypeError: an element of ``prims`` is not a :class:`Primitive` or :class:`MeshPart`.
    """
    names, bg = _check_args(prims, rig, background, noise_sigma, blur_sigma, cameras)
    # The same scene as the reference (primitives, then the background): every ray cast gets the
    # same hit, ties included.
    scene, geoms = _build_scene(prims, bg)
    jobs = []
    for name in names:
        cam = rig[name]
        sensor = (blur_sigma, noise_sigma, seed, rig.names.index(name))
        back = _background_view(cam, bg, light)
        jobs.append((scene, geoms, prims, cam, _cam_cache(cam), back, bg, sensor, light))
    if _WORKERS > 1 and len(jobs) > 1:
        if prims:  # build the ray-casting BVH here, not in two threads at once
            scene.cast_rays(o3d.core.Tensor(np.array([[0, 0, 0, 0, 0, 1]], dtype=np.float32)))
        with concurrent.futures.ThreadPoolExecutor(min(_WORKERS, len(jobs))) as pool:
            results = list(pool.map(lambda job: _render_camera(*job), jobs))
    else:
        results = [_render_camera(*job) for job in jobs]
    out = {name: view for name, (view, _) in zip(names, results, strict=True)}
    log.debug(
        "rendered %d views of %d primitives (%d rays cast)",
        len(out),
        len(prims),
        sum(k for _, k in results),
    )
    return out
