"""Stereo pairs → world points: semi-global matching, consistency checks, depth scoring.

Rectification and the disparity search range live in :mod:`armtrack.tracker.sensing.rectify`, the
parameters in :mod:`armtrack.tracker.sensing.stereo_config`; both are re-exported here, so this is
the one module to import for stereo.

:func:`match_pair` rectifies both images, runs ``cv2.StereoSGBM`` (3-way by default) on the part
of the rectified view that can see the region of interest (a world box, see :class:`StereoConfig`)
with a disparity search range derived from the depths of that box clipped to the working depth
range, rejects pixels that fail a left–right consistency check (a right-view disparity from
``cv2.ximgproc.createRightMatcher``, or SGBM's internal ``disp12MaxDiff`` check) and speckles,
reprojects with ``Q`` (``cv2.reprojectImageTo3D``) and maps the points to world mm.

:func:`depth_quality` scores a disparity map against rendered ground truth in the left rectified
view (see its docstring).
"""

from __future__ import annotations

import dataclasses
import logging
import time

import cv2
import numpy as np

from armtrack.tracker.sensing.cameras import Camera
from armtrack.tracker.sensing.rectify import (
    PairCalibration,
    _min_match_width,
    calibrate_pair,
    check_pair_range,
    disparity_range,
    rig_pairs,
)
from armtrack.tracker.sensing.stereo_config import StereoConfig, StereoError

__all__ = [
    "ARM_PART_IDS",
    "PairCalibration",
    "PairResult",
    "StereoConfig",
    "StereoError",
    "calibrate_pair",
    "check_pair_range",
    "depth_errors",
    "depth_quality",
    "disparity_range",
    "match_pair",
    "rig_pairs",
    "stereo_pair_points",
    "summarize_errors",
]

log = logging.getLogger(__name__)

#: Part ids scored by :func:`depth_quality`: upper arm, forearm, hand.
ARM_PART_IDS = (2, 3, 4)

_MODES = {
    "sgbm": cv2.StereoSGBM_MODE_SGBM,
    "sgbm_3way": cv2.StereoSGBM_MODE_SGBM_3WAY,
    "hh": cv2.StereoSGBM_MODE_HH,
    "hh4": cv2.StereoSGBM_MODE_HH4,
}


def _matcher(cfg: StereoConfig, d_min: int, num: int, channels: int) -> cv2.StereoSGBM:
    b = cfg.block_size
    return cv2.StereoSGBM_create(
        minDisparity=d_min,
        numDisparities=num,
        blockSize=b,
        P1=cfg.p1 * channels * b * b,
        P2=cfg.p2 * channels * b * b,
        disp12MaxDiff=int(np.ceil(cfg.lr_max_diff_px)) if cfg.lr_check == "internal" else -1,
        preFilterCap=cfg.pre_filter_cap,
        uniquenessRatio=cfg.uniqueness_ratio,
        speckleWindowSize=cfg.speckle_window,
        speckleRange=cfg.speckle_range_px,
        mode=_MODES[cfg.mode],
    )


@dataclasses.dataclass(frozen=True, eq=False)
class PairResult:
    """What one stereo pair produced.

    Attributes:
        points: (N, 3) float32 world points in mm (valid disparities inside the region of interest).
        colors: (N, 3) uint8 RGB of those points (from the rectified left image).
        normals: (N, 3) float32 unit world normals facing the camera (``cfg.normals == "image"``);
            zeros where unknown (depth edges, isolated pixels) or when not computed.
        disparity: (H, W) float32 disparity in the rectified left view, pixels; NaN = no match
            (or a point outside the region of interest).
        calib: the pair's rectification.
        timings: seconds per stage (``rectify``, ``match``, ``lr_check``, ``reproject``).
    """

    points: np.ndarray
    colors: np.ndarray
    disparity: np.ndarray
    calib: PairCalibration
    timings: dict[str, float]
    normals: np.ndarray | None = None


def _check_image(img: object, cam: Camera, what: str) -> np.ndarray:
    if (
        not isinstance(img, np.ndarray)
        or img.dtype != np.uint8
        or img.ndim != 3
        or img.shape[2] != 3
    ):
        got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
        raise ValueError(f"{what}: expected an (H, W, 3) uint8 RGB image, got {got}")
    if (img.shape[1], img.shape[0]) != cam.image_size:
        raise ValueError(
            f"{what}: expected {cam.width}x{cam.height} for camera {cam.name!r}, got {img.shape[1]}x{img.shape[0]}"
        )
    return img


def match_pair(
    left_img: np.ndarray, right_img: np.ndarray, calib: PairCalibration, cfg: StereoConfig
) -> PairResult:
    """Rectify, match and reproject one pair.

    Args:
        left_img, right_img: (H, W, 3) uint8 RGB images of the pair's left and right cameras.
        calib: from :func:`calibrate_pair`.
        cfg: stereo parameters.

    Returns:
        A :class:`PairResult` (world points in mm).

    Raises:
        ValueError: images of the wrong type or size.
    """
    _check_image(left_img, calib.left, f"left image ({calib.left.name})")
    _check_image(right_img, calib.right, f"right image ({calib.right.name})")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    W, H = calib.size
    d_min, num, (x0, y0, x1, y1) = disparity_range(calib, cfg)
    disparity = np.full((H, W), np.nan, dtype=np.float32)
    empty = PairResult(
        np.zeros((0, 3), np.float32),
        np.zeros((0, 3), np.uint8),
        disparity,
        calib,
        timings,
        np.zeros((0, 3), np.float32),
    )
    if x1 <= x0 or y1 <= y0:
        log.info("%s: the region of interest is not in view", calib.name)
        return empty
    check_pair_range(calib, cfg)
    c0 = max(0, x0 - (d_min + num))  # right-image columns that the window's matches can reach
    # SGBM needs a strip wider than its search range: widen a narrow one (left, then right)
    need = _min_match_width(cfg, d_min, num)
    c0 = min(c0, max(0, x1 - need))
    xe = max(x1, min(W, c0 + need))  # end of the matched strip (x1 unless widened)
    if calib.scale != 1.0:
        left_img = cv2.resize(left_img, calib.size, interpolation=cv2.INTER_AREA)
        right_img = cv2.resize(right_img, calib.size, interpolation=cv2.INTER_AREA)
    if not cfg.use_color:
        src_l = cv2.cvtColor(left_img, cv2.COLOR_RGB2GRAY)
        src_r = cv2.cvtColor(right_img, cv2.COLOR_RGB2GRAY)
    else:
        src_l, src_r = left_img, right_img
    # rectify only the window (maps are sliced, so no full-size remap is needed)
    rl = cv2.remap(
        src_l, calib.maps_left[0][y0:y1, c0:xe], calib.maps_left[1][y0:y1, c0:xe], cv2.INTER_LINEAR
    )
    rr = cv2.remap(
        src_r,
        calib.maps_right[0][y0:y1, c0:xe],
        calib.maps_right[1][y0:y1, c0:xe],
        cv2.INTER_LINEAR,
    )
    t1 = time.perf_counter()
    timings["rectify"] = t1 - t0
    channels = 1 if rl.ndim == 2 else 3
    left_m = _matcher(cfg, d_min, num, channels)
    d16 = left_m.compute(rl, rr)
    t2 = time.perf_counter()
    timings["match"] = t2 - t1
    disp = d16.astype(np.float32) / 16.0
    valid = (d16 > (d_min - 1) * 16) & (d16 > 0)
    if cfg.lr_check == "right_matcher":
        right_m = cv2.ximgproc.createRightMatcher(left_m)
        dr = (
            right_m.compute(rr, rl).astype(np.float32) / 16.0
        )  # right-view disparities, stored negated
        w = disp.shape[1]
        xs = np.arange(w, dtype=np.float32)[None, :] - disp
        xr = np.clip(np.rint(xs), 0, w - 1).astype(np.intp)
        d_right = -np.take_along_axis(dr, xr, axis=1)
        valid &= (xs >= 0) & (np.abs(disp - d_right) <= cfg.lr_max_diff_px)
    timings["lr_check"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    # keep the window itself (the strip left of it only fed the matches)
    off, end = x0 - c0, x1 - c0
    disp, valid, rl = disp[:, off:end], valid[:, off:end], rl[:, :end]
    if cfg.min_texture > 0:
        valid &= _texture_mask(
            rl[:, off:] if rl.ndim == 2 else cv2.cvtColor(rl[:, off:], cv2.COLOR_RGB2GRAY), cfg
        )
    shift = np.eye(4)
    shift[0, 3], shift[1, 3] = x0, y0
    xyz = cv2.reprojectImageTo3D(
        np.where(valid, disp, 0).astype(np.float32), (calib.Q @ shift).astype(np.float32)
    )
    xyz[~valid] = 0.0
    vv, uu = np.nonzero(valid)
    R = calib.T_world_rect[:3, :3].astype(np.float32)
    t = calib.T_world_rect[:3, 3].astype(np.float32)
    points = xyz[vv, uu] @ R.T + t
    # the region of interest is cut here already, so colours and normals are made for kept points only
    keep = np.all(
        (points >= np.asarray(cfg.roi_min_mm, np.float32))
        & (points <= np.asarray(cfg.roi_max_mm, np.float32)),
        axis=1,
    )
    drop_v, drop_u = vv[~keep], uu[~keep]
    vv, uu, points = vv[keep], uu[keep], points[keep]
    valid[drop_v, drop_u] = False
    if cfg.use_color:
        colors = rl[:, off:][vv, uu]
    else:
        win = (slice(y0, y1), slice(x0, x1))
        colors = cv2.remap(
            left_img, calib.maps_left[0][win], calib.maps_left[1][win], cv2.INTER_LINEAR
        )[vv, uu]
    if cfg.normals == "image":
        normals = _image_normals(xyz, valid, vv, uu, cfg.normals_max_jump_mm) @ R.T
    else:
        normals = np.zeros_like(points)
    disparity[y0:y1, x0:x1] = np.where(valid, disp, np.nan)
    timings["reproject"] = time.perf_counter() - t3
    return PairResult(
        points.astype(np.float32), colors, disparity, calib, timings, normals.astype(np.float32)
    )


def stereo_pair_points(
    left_img: np.ndarray,
    right_img: np.ndarray,
    pair_calib: PairCalibration,
    cfg: StereoConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """World points of one pair: ``(points (N, 3) float32 mm, colors (N, 3) uint8 RGB)``.

    The short form of :func:`match_pair`.
    """
    r = match_pair(left_img, right_img, pair_calib, StereoConfig() if cfg is None else cfg)
    return r.points, r.colors


def _texture_mask(grey: np.ndarray, cfg: StereoConfig) -> np.ndarray:
    """Pixels whose block has some texture: local standard deviation ≥ ``cfg.min_texture`` grey levels."""
    g = grey.astype(np.float32)
    k = (cfg.block_size, cfg.block_size)
    mean = cv2.boxFilter(g, -1, k)
    var = cv2.boxFilter(g * g, -1, k) - mean * mean
    return var >= cfg.min_texture**2


def _image_normals(
    xyz: np.ndarray, valid: np.ndarray, vv: np.ndarray, uu: np.ndarray, max_jump: float
) -> np.ndarray:
    """(N, 3) unit normals at pixels ``(vv, uu)`` of an organised point image, facing its origin.

    Central differences of the neighbouring pixels' points; zeros at image borders, next to
    invalid pixels and across depth jumps larger than ``max_jump`` (mm).
    """
    H, W = valid.shape
    n = np.zeros((len(vv), 3), np.float32)
    inner = (vv > 0) & (vv < H - 1) & (uu > 0) & (uu < W - 1)
    v, u = vv[inner], uu[inner]
    ok = valid[v, u + 1] & valid[v, u - 1] & valid[v + 1, u] & valid[v - 1, u]
    dx = xyz[v, u + 1] - xyz[v, u - 1]
    dy = xyz[v + 1, u] - xyz[v - 1, u]
    ok &= (np.abs(dx[:, 2]) < 2 * max_jump) & (np.abs(dy[:, 2]) < 2 * max_jump)
    c = np.stack(
        [
            dx[:, 1] * dy[:, 2] - dx[:, 2] * dy[:, 1],
            dx[:, 2] * dy[:, 0] - dx[:, 0] * dy[:, 2],
            dx[:, 0] * dy[:, 1] - dx[:, 1] * dy[:, 0],
        ],
        axis=1,
    )
    length = np.sqrt((c * c).sum(1))
    ok &= length > 0
    c = np.where(ok[:, None], c / np.maximum(length, 1e-12)[:, None], 0.0)
    c[(c * xyz[v, u]).sum(1) > 0] *= -1  # face the camera (the rectified-left origin)
    n[inner] = c
    return n


def depth_errors(
    disparity: np.ndarray,
    calib: PairCalibration,
    depth_mm: np.ndarray,
    part_id: np.ndarray,
    parts: tuple[int, ...] = ARM_PART_IDS,
) -> tuple[np.ndarray, int]:
    """Absolute depth errors (mm) of the matched scored pixels and the number of scored pixels.

    See :func:`depth_quality` for the method and the arguments.
    """
    W, H = calib.size
    if disparity.shape != (H, W):
        raise ValueError(
            f"disparity: expected shape {(H, W)} (rectified view), got {disparity.shape}"
        )
    cam = calib.left
    if depth_mm.shape != (cam.height, cam.width) or part_id.shape != (cam.height, cam.width):
        raise ValueError(
            f"depth_mm/part_id: expected shape {(cam.height, cam.width)}, got {depth_mm.shape}, {part_id.shape}"
        )
    mx, my = calib.src_left[..., 0], calib.src_left[..., 1]
    true_d = cv2.remap(depth_mm.astype(np.float32), mx, my, cv2.INTER_NEAREST, borderValue=0)
    # bilinear depth where the surface is smooth (no depth edge within the 2×2 neighbourhood)
    lin_d = cv2.remap(depth_mm.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderValue=0)
    true_d = np.where(np.abs(lin_d - true_d) < 10.0, lin_d, true_d)
    labels = cv2.remap(part_id.astype(np.uint8), mx, my, cv2.INTER_NEAREST, borderValue=0)
    scored = np.isin(labels, parts) & (true_d > 0)
    n = int(scored.sum())
    d = np.nan_to_num(disparity, nan=0.0)
    matched = scored & (d > 0)
    if not matched.any():
        return np.zeros(0), n
    f, cx, cy = calib.P1[0, 0], calib.P1[0, 2], calib.P1[1, 2]
    v, u = np.nonzero(matched)
    ray_r = np.stack([(u - cx) / f, (v - cy) / f, np.ones(len(u))], axis=-1)
    z_true = true_d[v, u] / (ray_r @ calib.R1[:, 2])  # R1ᵀ ray_r has this z in the left camera
    z_pred = calib.focal_px * calib.baseline_mm / d[v, u]
    return np.abs(z_pred - z_true), n


def summarize_errors(errors: np.ndarray, n_scored: int) -> dict[str, float]:
    """``{"median_mm", "p90_mm", "completeness", "n_pixels"}`` from :func:`depth_errors` output."""
    nan = float("nan")
    if n_scored == 0:
        return {"median_mm": nan, "p90_mm": nan, "completeness": nan, "n_pixels": 0}
    if len(errors) == 0:
        return {"median_mm": nan, "p90_mm": nan, "completeness": 0.0, "n_pixels": n_scored}
    return {
        "median_mm": float(np.median(errors)),
        "p90_mm": float(np.percentile(errors, 90)),
        "completeness": len(errors) / n_scored,
        "n_pixels": n_scored,
    }


def depth_quality(
    disparity: np.ndarray,
    calib: PairCalibration,
    depth_mm: np.ndarray,
    part_id: np.ndarray,
    parts: tuple[int, ...] = ARM_PART_IDS,
) -> dict[str, float]:
    """Depth error of a disparity map against rendered ground truth, on arm pixels.

    The true z-depth and labels of the *original* (full-resolution) left image are looked up at the
    source of every pixel of the left rectified view (labels: nearest pixel; depth: bilinear where
    the four neighbours lie within 10 mm of the nearest one, nearest across depth edges) and
    converted to rectified z-depth along that pixel's ray; the predicted depth is ``f B / d``.
    Scored pixels are those whose source pixel has a label in ``parts`` and a surface
    (``depth_mm > 0``). This scores the pair's disparity map (before fusion and filtering).

    Args:
        disparity: (H, W) rectified-left disparity in pixels, NaN (or ≤ 0) = no match.
        calib: the pair's rectification.
        depth_mm: (H, W) true z-depth of the original left image, mm, 0 = none.
        part_id: (H, W) uint8 true labels of the original left image.
        parts: the part ids scored.

    Returns:
        ``{"median_mm", "p90_mm", "completeness", "n_pixels"}``: absolute depth error median and
        90th percentile over matched scored pixels (NaN when none), the fraction of scored pixels
        that have a match, and the number of scored pixels (in the rectified view).

    Raises:
        ValueError: arrays of the wrong shape.
    """
    return summarize_errors(*depth_errors(disparity, calib, depth_mm, part_id, parts))
