"""Truth-free removal of the background (floor, back wall) and far clutter from a fused cloud.

Three steps, each from the data and the calibration only (never from rendered labels):

1. **Working volume** (:func:`working_volume`): a point is kept only if both cameras of at least
   one stereo pair of the rig see it (in front of them, inside their images) at a depth between
   ``near_mm`` and ``far_mm``; anything else cannot be a matched body point.
2. **Planes**: a seeded RANSAC (like open3d's ``segment_plane``, which is parallel and not
   reproducible run to run) finds the largest planes in turn. A plane is
   removed only if it is large (``min_plane_share`` of the points in the volume and
   ``min_plane_points``), oriented like a floor or a wall (its normal within ``max_tilt_deg`` of
   world Z, which is up in :mod:`armtrack.tracker.sensing.cameras`, or within ``max_tilt_deg`` of
   horizontal), and far from the body: the volume's centre (where the cameras' optical axes meet)
   and every camera lie on the same side of it, at least ``min_plane_offset_mm`` from it. That
   guard is what keeps the torso's own flat-ish front: it passes close to the centre, and the
   cameras look at it, not past it. A removed plane takes its inliers, every point behind it
   (seen from the centre) and a ``plane_margin_mm`` slab in front of it, since stereo depth noise
   spreads a distant wall into a thick layer. A rejected plane's inliers are kept but left out of
   the later plane searches.
3. **Clusters**: open3d's DBSCAN (``cluster_eps_mm``, ``cluster_min_points``) on what is left; the
   largest cluster within ``centre_radius_mm`` of the centre is kept, with every other cluster of
   at least ``min_cluster_share`` of its size within that radius (a limb cut off by missing stereo
   points); DBSCAN noise and other clusters are removed.

RANSAC is seeded (``seed``) and DBSCAN has no randomness, so a frame always gives the same result.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from typing import Annotated

import numpy as np
import open3d as o3d
from pydantic import Field
from pydantic.dataclasses import dataclass as pydantic_dataclass

from armtrack.config import STRICT_FINITE
from armtrack.errors import InputError
from armtrack.tracker.sensing.cameras import Rig

__all__ = [
    "REASONS",
    "Plane",
    "SegmentConfig",
    "SegmentResult",
    "remove_background",
    "volume_centre",
    "working_volume",
]

log = logging.getLogger(__name__)

#: Why a point was removed, in the order the steps run (``kept`` counts the points that stay).
REASONS = ("nonfinite", "volume", "plane", "cluster_noise", "cluster_far", "kept")

Pos = Annotated[float, Field(gt=0.0)]
NonNeg = Annotated[float, Field(ge=0.0)]


@pydantic_dataclass(config=STRICT_FINITE)
class SegmentConfig:
    """Background removal parameters (lengths in mm, angles in degrees)."""

    near_mm: Pos = 300.0
    """Nearest depth (along a camera's optical axis) of the working volume."""
    far_mm: Pos = 3500.0
    """Farthest depth of the working volume (far clutter beyond it is removed)."""
    image_margin_px: NonNeg = 0.0
    """A point must project at least this far inside both images of a pair."""
    planes: bool = True
    """Look for and remove floor and wall planes."""
    plane_distance_mm: Pos = 25.0
    """RANSAC inlier distance of a plane."""
    plane_iterations: Annotated[int, Field(ge=1)] = 500
    """RANSAC iterations per plane."""
    plane_sample: Annotated[int, Field(ge=0)] = 1000
    """RANSAC scores its hypotheses on a seeded draw of at most this many of the searched points
    (0: all of them); the winner's inliers are then found among all. A draw of 1,000 holds
    fewer than 20 of a plane's points (of the 5% a removed plane must hold) with a probability
    below 1e-10, and the hypotheses' cost no longer grows with the cloud."""
    max_planes: Annotated[int, Field(ge=0)] = 8
    """Most planes searched (removed or rejected)."""
    min_plane_share: Annotated[float, Field(ge=0.0, le=1.0)] = 0.05
    """A plane is removed only if it holds at least this share of the points in the volume."""
    min_plane_points: Annotated[int, Field(ge=3)] = 50
    """A plane is removed only if it holds at least this many points; the search stops below it."""
    max_tilt_deg: Annotated[float, Field(ge=0.0, le=45.0)] = 20.0
    """A removed plane is horizontal (normal within this angle of world Z: a floor) or vertical
    (normal within this angle of horizontal: a wall)."""
    min_plane_offset_mm: Pos = 400.0
    """A removed plane lies at least this far from the volume's centre, on the far side from every
    camera (the torso's front passes close to the centre, so it is never removed)."""
    plane_margin_mm: NonNeg = 150.0
    """Points up to this far in front of a removed plane (toward the centre) go with it."""
    min_plane_extent_mm: NonNeg = 1000.0
    """A removed plane's inliers span at least this much in both directions within the plane
    (5th–95th percentile): a floor or a wall fills the view, while the flat side of a body
    (the flank with an arm hanging along it, well off the volume's centre) spans well under a
    metre across (0: no such guard)."""
    clusters: bool = True
    """Keep only the body's cluster(s) near the centre."""
    cluster_eps_mm: Pos = 50.0
    """DBSCAN neighbourhood radius."""
    cluster_min_points: Annotated[int, Field(ge=1)] = 5
    """DBSCAN: neighbours that make a core point."""
    cluster_voxel_mm: NonNeg = 20.0
    """DBSCAN runs on the centroids of a voxel grid of this size, each point taking its voxel's
    label (0: on every point). DBSCAN's cost grows with the points times their neighbours, and
    a body's stereo cloud holds several points per 20 mm cell, while ``cluster_eps_mm`` (50)
    stays well above the cell."""
    centre_radius_mm: Pos = 900.0
    """A kept cluster has a point within this distance of the volume's centre."""
    min_cluster_share: Annotated[float, Field(ge=0.0, le=1.0)] = 0.05
    """Other clusters near the centre are kept if at least this share of the largest one's size."""
    seed: int = 0
    """Seed of the plane RANSAC (same seed and cloud: same result)."""

    def __post_init__(self) -> None:
        if self.near_mm >= self.far_mm:
            raise ValueError(f"near_mm must be below far_mm, got {self.near_mm} and {self.far_mm}")
        if self.plane_margin_mm >= self.min_plane_offset_mm:
            raise ValueError(
                f"plane_margin_mm ({self.plane_margin_mm}) must be below min_plane_offset_mm "
                f"({self.min_plane_offset_mm}), or a removed plane's slab reaches the centre"
            )


@dataclasses.dataclass(frozen=True)
class Plane:
    """A plane found by RANSAC: points ``x`` with ``normal · x + offset_mm = 0``.

    Attributes:
        normal: (3,) unit normal, pointing toward the volume's centre.
        offset_mm: plane offset, mm.
        inliers: RANSAC inliers.
        removed: whether it passed the guards and was removed.
        kind: ``floor``, ``wall``, or why it was kept (``tilted``, ``small``, ``near``,
            ``narrow``: its inliers span less than ``min_plane_extent_mm`` across).
    """

    normal: tuple[float, float, float]
    offset_mm: float
    inliers: int
    removed: bool
    kind: str


@dataclasses.dataclass(frozen=True, eq=False)
class SegmentResult:
    """The outcome of :func:`remove_background` on one cloud of N points.

    Attributes:
        kept: (N,) bool, the points that stay (the body).
        planes: every plane searched, in order.
        labels: (N,) int DBSCAN labels (-1 noise; -2 for points removed before clustering).
        counts: points per reason of :data:`REASONS` (they sum to N).
        centre_mm: (3,) the volume's centre used.
        seconds: time taken.
    """

    kept: np.ndarray
    planes: tuple[Plane, ...]
    labels: np.ndarray
    counts: dict[str, int]
    centre_mm: np.ndarray
    seconds: float


def volume_centre(rig: Rig) -> np.ndarray:
    """(3,) the point nearest (least squares) to every camera's optical axis, mm.

    Raises:
        InputError: the rig has fewer than two cameras, or their axes are parallel.
    """
    if len(rig.cameras) < 2:
        raise InputError(f"rig: need at least two cameras for a volume centre, got {len(rig)}")
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for cam in rig.cameras:
        d = cam.T_world_cam[:3, 2] / np.linalg.norm(cam.T_world_cam[:3, 2])
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ cam.center_mm
    if np.linalg.cond(A) > 1e8:
        raise InputError("rig: the cameras' optical axes are parallel; no centre of the volume")
    return np.linalg.solve(A, b)


def working_volume(points_mm: np.ndarray, rig: Rig, cfg: SegmentConfig) -> np.ndarray:
    """(N,) bool: both cameras of at least one pair see the point, at a depth in [near, far].

    Args:
        points_mm: (N, 3) finite world points, mm.
        rig: the calibrated rig; its ``pairs`` (or, without pairs, every camera pair) are used.
        cfg: ``near_mm``, ``far_mm``, ``image_margin_px``.
    """
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    seen = {}
    m = cfg.image_margin_px
    for cam in rig.cameras:
        if len(pts) == 0:
            seen[cam.name] = np.zeros(0, bool)
            continue
        uv, depth = cam.project(pts)
        uv, depth = np.asarray(uv), np.asarray(depth)
        seen[cam.name] = (
            (depth >= cfg.near_mm)
            & (depth <= cfg.far_mm)
            & (uv[:, 0] >= -0.5 + m)
            & (uv[:, 0] <= cam.width - 0.5 - m)
            & (uv[:, 1] >= -0.5 + m)
            & (uv[:, 1] <= cam.height - 0.5 - m)
        )
    names = rig.names
    pairs = rig.pairs or tuple((a, b) for i, a in enumerate(names) for b in names[i + 1 :])
    inside = np.zeros(len(pts), bool)
    for a, b in pairs:
        inside |= seen[a] & seen[b]
    return inside


def _check_points(points_mm: object) -> np.ndarray:
    try:
        pts = np.asarray(points_mm, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InputError(
            f"points_mm: expected an (N, 3) array of numbers, got {type(points_mm).__name__} ({err})"
        ) from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points_mm: expected shape (N, 3), got {pts.shape}")
    return pts


def _ransac_plane(
    pts: np.ndarray,
    threshold: float,
    iterations: int,
    rng: np.random.Generator,
    sample: int = 0,
) -> tuple[np.ndarray, float, np.ndarray] | None:
    """The plane with the most inliers among ``iterations`` random 3-point samples, refit to them.

    Single-threaded and driven by ``rng`` (open3d's ``segment_plane`` is parallel and not
    reproducible run to run); the hypotheses are drawn from and scored on at most ``sample``
    points (0: all), the winner's inliers are found among all points, and the refit is the
    least-squares plane of those, whose inliers are then recounted. Returns ``(unit normal,
    offset, inlier indices)`` or ``None`` (no plane).
    """
    n = len(pts)
    if n < 3:
        return None
    every = pts
    if 0 < sample < n:
        pts = pts[np.sort(rng.choice(n, sample, replace=False))]
        n = sample
    best_count, best = -1, None
    for chunk in range(0, iterations, 128):
        k = min(128, iterations - chunk)
        s = rng.integers(0, n, size=(k, 3))  # repeated indices give no normal: skipped
        a, b, c = pts[s[:, 0]], pts[s[:, 1]], pts[s[:, 2]]
        nrm = np.cross(b - a, c - a)
        length = np.linalg.norm(nrm, axis=1)
        good = length > 1e-9
        if not good.any():
            continue
        nrm = nrm[good] / length[good, None]
        off = -(nrm * a[good]).sum(1)
        counts = (np.abs(pts @ nrm.T + off) <= threshold).sum(0)
        i = int(counts.argmax())
        if counts[i] > best_count:
            best_count, best = int(counts[i]), (nrm[i], float(off[i]))
    if best is None:
        return None
    pts = every
    inl = np.flatnonzero(np.abs(pts @ best[0] + best[1]) <= threshold)
    if len(inl) >= 3:
        mean = pts[inl].mean(0)
        normal = np.linalg.svd(pts[inl] - mean, full_matrices=False)[2][-1]
        offset = -float(normal @ mean)
        refit = np.flatnonzero(np.abs(pts @ normal + offset) <= threshold)
        if len(refit) >= len(inl):
            return normal, offset, refit
    return best[0], best[1], inl


def _judge_plane(
    normal: np.ndarray,
    offset: float,
    n_in: int,
    n_volume: int,
    centre: np.ndarray,
    cams: np.ndarray,
    cfg: SegmentConfig,
) -> str:
    """``floor``/``wall`` if the plane may be removed, else why not (``small``, ``tilted``, ``near``)."""
    if n_in < max(cfg.min_plane_points, cfg.min_plane_share * n_volume):
        return "small"
    up = abs(float(normal[2]))
    tilt = math.radians(cfg.max_tilt_deg)
    if up >= math.cos(tilt):
        kind = "floor"
    elif up <= math.sin(tilt):
        kind = "wall"
    else:
        return "tilted"
    d_centre = float(normal @ centre + offset)
    d_cams = cams @ normal + offset
    if d_centre < cfg.min_plane_offset_mm or not np.all(d_cams > 0):
        return "near"
    return kind


def _extent(inliers: np.ndarray, normal: np.ndarray) -> float:
    """The smaller in-plane span (mm) of a plane's inliers ``(n, 3)``: 5th to 95th percentile
    along each principal direction of the inliers within the plane."""
    p = inliers - inliers.mean(axis=0)
    p = p - np.outer(p @ normal, normal)  # onto the plane
    _, _, vt = np.linalg.svd(p, full_matrices=False)
    spans = [np.subtract(*np.percentile(p @ vt[i], [95, 5])) for i in range(2)]
    return float(min(spans))


def _dbscan(pts: np.ndarray, cfg: SegmentConfig) -> np.ndarray:
    """open3d's DBSCAN labels ``(N,)`` (-1 noise) of ``pts (N, 3)``, on the centroids of a
    ``cluster_voxel_mm`` grid (each point takes its voxel's label) unless that is 0."""
    if cfg.cluster_voxel_mm > 0:
        cell = np.floor(pts / cfg.cluster_voxel_mm).astype(np.int64)
        cell -= cell.min(axis=0)
        key = np.ravel_multi_index(tuple(cell.T), tuple(cell.max(axis=0) + 1))
        _, voxel, count = np.unique(key, return_inverse=True, return_counts=True)
        centroids = np.zeros((len(count), 3))
        np.add.at(centroids, voxel, pts)
        centroids /= count[:, None]
    else:
        voxel, centroids = np.arange(len(pts)), pts
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centroids))
    lab = np.asarray(pc.cluster_dbscan(cfg.cluster_eps_mm, cfg.cluster_min_points), np.int64)
    return lab[voxel]


def remove_background(
    points_mm: np.ndarray,
    rig: Rig,
    cfg: SegmentConfig | None = None,
) -> SegmentResult:
    """Remove the floor, the back wall and far clutter from one fused world cloud.

    Args:
        points_mm: (N, 3) world points, mm (e.g. ``FusedCloud.points``); normals and colours are
            not needed: index them with the result's ``kept``.
        rig: the calibrated rig that produced the cloud (its cameras and pairs).
        cfg: parameters (defaults when ``None``).

    Returns:
        A :class:`SegmentResult`; non-finite points are removed (reason ``nonfinite``), an empty
        cloud gives an empty result.

    Raises:
        InputError: ``points_mm`` is not (N, 3) numbers, or the rig has too few cameras.
    """
    t0 = time.perf_counter()
    cfg = SegmentConfig() if cfg is None else cfg
    pts = _check_points(points_mm)
    n = len(pts)
    centre = volume_centre(rig)
    cams = np.stack([c.center_mm for c in rig.cameras])
    counts = dict.fromkeys(REASONS, 0)
    labels = np.full(n, -2, dtype=np.int64)

    finite = np.isfinite(pts).all(axis=1)
    counts["nonfinite"] = int(n - finite.sum())
    if counts["nonfinite"]:
        log.warning("remove_background: %d non-finite points removed", counts["nonfinite"])
    idx = np.flatnonzero(finite)
    inside = working_volume(pts[idx], rig, cfg)
    counts["volume"] = int((~inside).sum())
    idx = idx[inside]
    n_volume = len(idx)

    planes: list[Plane] = []
    if cfg.planes and n_volume:
        rng = np.random.default_rng(cfg.seed)
        live = np.ones(n_volume, bool)  # still a body candidate
        search = np.ones(n_volume, bool)  # still searched for planes
        sub = pts[idx]
        for _ in range(cfg.max_planes):
            cand = np.flatnonzero(search)
            if len(cand) < max(cfg.min_plane_points, 3):
                break
            fit = _ransac_plane(
                sub[cand], cfg.plane_distance_mm, cfg.plane_iterations, rng, cfg.plane_sample
            )
            if fit is None:
                break
            normal, offset, inl = fit
            if len(inl) < cfg.min_plane_points:
                break
            if normal @ centre + offset < 0:
                normal, offset = -normal, -offset
            inl = cand[np.asarray(inl, dtype=np.int64)]
            kind = _judge_plane(normal, offset, len(inl), n_volume, centre, cams, cfg)
            if kind in ("floor", "wall") and _extent(sub[inl], normal) < cfg.min_plane_extent_mm:
                kind = "narrow"
            removed = kind in ("floor", "wall")
            if removed:
                gone = (sub @ normal + offset) < cfg.plane_margin_mm
                gone[inl] = True
                live &= ~gone
                search &= ~gone
            else:
                search[inl] = False
            planes.append(Plane(tuple(float(v) for v in normal), offset, len(inl), removed, kind))
            log.debug("plane %s: %d inliers, %s", normal.round(3).tolist(), len(inl), kind)
        counts["plane"] = int((~live).sum())
        idx = idx[live]

    if cfg.clusters and len(idx):
        lab = _dbscan(pts[idx], cfg)
        labels[idx] = lab
        noise = lab < 0
        counts["cluster_noise"] = int(noise.sum())
        keep = np.zeros(len(idx), bool)
        if lab.max(initial=-1) >= 0:
            near_centre = np.linalg.norm(pts[idx] - centre, axis=1) <= cfg.centre_radius_mm
            sizes = np.bincount(lab[~noise])
            close = np.zeros(len(sizes), bool)
            close[np.unique(lab[~noise & near_centre])] = True
            if close.any():
                biggest = sizes[close].max()
                chosen = close & (sizes >= cfg.min_cluster_share * biggest)
                keep = ~noise & chosen[np.maximum(lab, 0)]
        counts["cluster_far"] = int((~keep & ~noise).sum())
        idx = idx[keep]

    kept = np.zeros(n, bool)
    kept[idx] = True
    counts["kept"] = len(idx)
    seconds = time.perf_counter() - t0
    log.debug("remove_background: %s in %.3f s", counts, seconds)
    return SegmentResult(kept, tuple(planes), labels, counts, centre, seconds)
