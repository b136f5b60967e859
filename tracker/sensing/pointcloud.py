"""Fused, filtered world point clouds from all stereo pairs of a rig (open3d at the edge).

Each pair of the rig is matched by :func:`armtrack.tracker.sensing.stereo.match_pair` (which already drops points
outside the region-of-interest box of :class:`armtrack.tracker.sensing.stereo.StereoConfig`); the world points of
all pairs (mm, world frame of :mod:`armtrack.tracker.sensing.cameras`) are concatenated and filtered: the ROI box
again (a plain axis-aligned mask, for points given directly to :func:`filter_cloud`), then with
open3d: voxel down-sampling (which also merges the pairs' overlapping points, averaging positions,
colours and normals), statistical outlier removal, and normals (by default from each disparity
image's organised points, averaged per voxel; optionally open3d's k-d tree estimate, oriented
toward the nearest camera).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import open3d as o3d

from armtrack.tracker.sensing.cameras import Rig
from armtrack.tracker.sensing.stereo import PairResult, StereoConfig, match_pair, rig_pairs

__all__ = [
    "FusedCloud",
    "filter_cloud",
    "frame_point_cloud",
    "read_ply",
    "write_ply",
]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, eq=False)
class FusedCloud:
    """The fused point cloud of one frame set.

    Attributes:
        points: (N, 3) float32 world points, mm.
        normals: (N, 3) float32 unit normals (zeros when normal estimation is off).
        colors: (N, 3) uint8 RGB.
        timings: seconds per stage: ``rectify``, ``match``, ``lr_check``, ``reproject`` (summed
            over pairs), ``roi``, ``voxel``, ``outliers``, ``normals``, ``total``.
        pairs: the per-pair results (disparity maps, for scoring), in rig order.
        n_raw: points before filtering.
    """

    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    timings: dict[str, float]
    pairs: tuple[PairResult, ...] = ()
    n_raw: int = 0


def filter_cloud(
    points: np.ndarray,
    colors: np.ndarray,
    cfg: StereoConfig,
    viewpoints: np.ndarray | None = None,
    normals: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, float]]:
    """Crop to the region of interest, down-sample, remove outliers, finish the normals.

    Args:
        points: (N, 3) world points, mm.
        colors: (N, 3) uint8 RGB.
        cfg: the ROI box and filter parameters.
        viewpoints: (C, 3) camera centres (mm); open3d normals are flipped toward the nearest one.
        normals: (N, 3) per-point normals to carry through (``cfg.normals == "image"``); averaged
            per voxel and re-normalised.

    Returns:
        ``(points (M, 3) float32, normals (M, 3) float32, colors (M, 3) uint8, timings)``; normals
        are zero where unknown.
    """
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    col = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    nrm = (
        np.zeros_like(pts)
        if normals is None
        else np.asarray(normals, dtype=np.float32).reshape(-1, 3)
    )
    lo, hi = np.asarray(cfg.roi_min_mm, np.float32), np.asarray(cfg.roi_max_mm, np.float32)
    keep = np.all((pts >= lo) & (pts <= hi), axis=1)
    pts, col, nrm = pts[keep], col[keep], nrm[keep]
    timings["roi"] = time.perf_counter() - t0
    if not cfg.filter_cloud or len(pts) == 0:
        if cfg.normals != "image":
            nrm = np.zeros_like(pts)
        return pts, nrm, col, timings
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    pc.colors = o3d.utility.Vector3dVector(col.astype(np.float64) / 255.0)
    if cfg.normals == "image":
        pc.normals = o3d.utility.Vector3dVector(nrm.astype(np.float64))
    t1 = time.perf_counter()
    if cfg.voxel_mm > 0:
        pc = pc.voxel_down_sample(cfg.voxel_mm)
    t2 = time.perf_counter()
    timings["voxel"] = t2 - t1
    if cfg.outlier_neighbors > 0 and len(pc.points) > cfg.outlier_neighbors:
        pc, _ = pc.remove_statistical_outlier(cfg.outlier_neighbors, cfg.outlier_std_ratio)
    t3 = time.perf_counter()
    timings["outliers"] = t3 - t2
    pts = np.asarray(pc.points, dtype=np.float32)
    col = np.clip(np.rint(np.asarray(pc.colors) * 255.0), 0, 255).astype(np.uint8)
    if cfg.normals == "image" and pc.has_normals():
        nrm = np.asarray(pc.normals, dtype=np.float32)
        length = np.linalg.norm(nrm, axis=1, keepdims=True)
        nrm = np.where(length > 1e-3, nrm / np.maximum(length, 1e-12), 0.0).astype(np.float32)
    elif cfg.normals == "open3d" and len(pts) >= 3:
        pc.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(cfg.normals_radius_mm, cfg.normals_max_nn)
        )
        nrm = np.asarray(pc.normals, dtype=np.float32)
        if viewpoints is not None and len(viewpoints):
            vp = np.asarray(viewpoints, dtype=np.float32).reshape(-1, 3)
            d2 = ((pts[:, None, :] - vp[None]) ** 2).sum(-1)
            to_cam = vp[d2.argmin(1)] - pts
            nrm[(nrm * to_cam).sum(1) < 0] *= -1
    else:
        nrm = np.zeros_like(pts)
    timings["normals"] = time.perf_counter() - t3
    return pts, nrm, col, timings


def frame_point_cloud(
    images: Mapping[str, np.ndarray], rig: Rig, cfg: StereoConfig | None = None
) -> FusedCloud:
    """Stereo on every pair of ``rig``, fused and filtered into one world cloud.

    Args:
        images: ``{camera name: (H, W, 3) uint8 RGB}``; every camera of every pair must be present.
        rig: the calibrated rig (its ``pairs`` are used).
        cfg: stereo and filter parameters (defaults when ``None``).

    Returns:
        A :class:`FusedCloud` (mm, world frame).

    Raises:
        ValueError: the rig has no pairs, or an image is missing or malformed.
        tracker.stereo.StereoError: a pair cannot be rectified.
    """
    cfg = StereoConfig() if cfg is None else cfg
    if not rig.pairs:
        raise ValueError("rig: expected at least one stereo pair (rig.pairs is empty)")
    missing = [n for pair in rig.pairs for n in pair if n not in images]
    if missing:
        raise ValueError(
            f"images: missing the images of cameras {sorted(set(missing))}; got {sorted(images)}"
        )
    t0 = time.perf_counter()
    calibs = rig_pairs(rig, cfg)
    timings: dict[str, float] = {"rectify": 0.0, "match": 0.0, "lr_check": 0.0, "reproject": 0.0}
    results = []
    for calib in calibs:
        r = match_pair(images[calib.left.name], images[calib.right.name], calib, cfg)
        for k, v in r.timings.items():
            timings[k] = timings.get(k, 0.0) + v
        results.append(r)
    pts = np.concatenate([r.points for r in results]) if results else np.zeros((0, 3), np.float32)
    col = np.concatenate([r.colors for r in results]) if results else np.zeros((0, 3), np.uint8)
    nrm = np.concatenate([r.normals for r in results]) if results else np.zeros((0, 3), np.float32)
    centres = np.stack([c.center_mm for c in rig.cameras])
    p, n, c, ft = filter_cloud(pts, col, cfg, centres, nrm)
    timings.update(ft)
    timings["total"] = time.perf_counter() - t0
    log.debug("fused %d pair points into %d", len(pts), len(p))
    return FusedCloud(
        points=p, normals=n, colors=c, timings=timings, pairs=tuple(results), n_raw=len(pts)
    )


def write_ply(cloud: FusedCloud, path: str) -> None:
    """Write the cloud as a binary PLY (positions in mm, normals, colours) through open3d.

    The file is written to a temporary name beside ``path`` and renamed into place.
    """
    import os
    import tempfile

    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points.astype(np.float64)))
    if len(cloud.points):
        pc.normals = o3d.utility.Vector3dVector(cloud.normals.astype(np.float64))
        pc.colors = o3d.utility.Vector3dVector(cloud.colors.astype(np.float64) / 255.0)
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".ply", dir=dest.parent)
    os.close(fd)
    try:
        if not len(cloud.points):  # open3d refuses to write an empty cloud: the header alone
            Path(tmp).write_bytes(_EMPTY_PLY)
        elif not o3d.io.write_point_cloud(tmp, pc, write_ascii=False):
            raise OSError(f"{dest}: open3d could not write the PLY file")
        os.replace(tmp, dest)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


#: A PLY of no points (a frame with nothing in view), as :func:`write_ply` writes it.
_EMPTY_PLY = (
    b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty double x\n"
    b"property double y\nproperty double z\nend_header\n"
)


def read_ply(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a PLY written by :func:`write_ply`: ``(points, normals, colors uint8)`` (empty
    arrays for a cloud of no points)."""
    with open(path, "rb") as fh:
        if fh.read(len(_EMPTY_PLY)) == _EMPTY_PLY:
            z = np.zeros((0, 3), np.float32)
            return z, z.copy(), np.zeros((0, 3), np.uint8)
    pc = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pc.points, dtype=np.float32)
    nrm = np.asarray(pc.normals, dtype=np.float32) if pc.has_normals() else np.zeros_like(pts)
    col = (
        (np.asarray(pc.colors) * 255).round().astype(np.uint8)
        if pc.has_colors()
        else np.zeros((len(pts), 3), np.uint8)
    )
    return pts, nrm, col
