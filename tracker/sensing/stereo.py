"""Stereo pairs → world points: rectification, semi-global matching, consistency checks.

Conventions are those of :mod:`armtrack.tracker.sensing.cameras` (OpenCV camera frames, ``T_world_cam``, mm).
For a pair ``(left, right)`` :func:`calibrate_pair` runs ``cv2.stereoRectify`` (horizontal,
``CALIB_ZERO_DISPARITY``) and caches the ``initUndistortRectifyMap`` maps. The **rectified left
frame** is the left camera frame rotated by ``R1`` (``p_rect = R1 p_left``); ``P1`` / ``P2`` are the
rectified projections and ``Q`` maps ``(u, v, disparity, 1)`` to homogeneous rectified-left points
in mm. Disparities are in pixels, ``d = u_left - u_right > 0``; the rectified z-depth is
``z = f B / d``.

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
from typing import Literal

import cv2
import numpy as np
from armtrack.tracker.sensing.cameras import Camera, Rig
from pydantic.dataclasses import dataclass as pydantic_dataclass

from armtrack.config import STRICT

__all__ = [
    "ARM_PART_IDS",
    "PairCalibration",
    "PairResult",
    "StereoConfig",
    "StereoError",
    "calibrate_pair",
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


class StereoError(ValueError):
    """A stereo pair that cannot be rectified or matched; the message names the pair."""


@pydantic_dataclass(config=STRICT)
class StereoConfig:
    """Stereo matching, fusion and point-cloud filtering parameters (lengths in mm)."""

    min_depth_mm: float = 1200.0
    """Nearest working depth; sets the largest disparity searched."""
    max_depth_mm: float = 3500.0
    """Farthest working depth; sets the smallest disparity searched."""
    roi_min_mm: tuple[float, float, float] = (-700.0, -600.0, -1100.0)
    """Lower corner of the world region of interest (axis-aligned box) around the arm."""
    roi_max_mm: tuple[float, float, float] = (1100.0, 1100.0, 800.0)
    """Upper corner of the world region of interest."""
    crop_to_roi: bool = True
    """Match only the part of each rectified view that sees the region of interest, and search only
    the disparities its depths need (much faster; points outside the box are dropped anyway)."""
    rectify_alpha: float = 0.0
    """``cv2.stereoRectify`` free scaling: 0 keeps only valid pixels, 1 keeps every source pixel."""
    scale: float = 0.5
    """Resolution of the matching relative to the camera images (0.5: images are area-averaged to
    half size before rectification; 4× fewer pixels and half the disparities, ~8× faster)."""
    mode: Literal["sgbm", "sgbm_3way", "hh", "hh4"] = "sgbm_3way"
    """``cv2.StereoSGBM`` mode."""
    use_color: bool = False
    """Match the 3-channel images (slower) instead of grey."""
    block_size: int = 5
    """Matched block size in pixels (odd)."""
    p1: int = 4
    """Small-disparity-change penalty, per channel and block pixel: ``P1 = p1 * channels * block_size²``."""
    p2: int = 32
    """Large-disparity-change penalty, same scaling as ``p1`` (must exceed it)."""
    uniqueness_ratio: int = 10
    """Percent by which the best cost must beat the second best."""
    pre_filter_cap: int = 63
    """Clip of the x-derivative pre-filter."""
    lr_check: Literal["right_matcher", "internal", "off"] = "internal"
    """Left–right consistency: ``right_matcher`` computes the right-view disparity with
    ``cv2.ximgproc.createRightMatcher`` (a second SGBM pass); ``internal`` uses SGBM's
    ``disp12MaxDiff``, which derives the right-view disparity from the same cost volume."""
    lr_max_diff_px: float = 1.0
    """Largest left–right disagreement kept, pixels."""
    min_texture: float = 1.5
    """Reject pixels whose matching block is flat: local standard deviation of the grey rectified
    left image below this many grey levels (uniform backgrounds); 0 disables."""
    speckle_window: int = 300
    """Largest blob of similar disparities removed as a speckle, in pixels at the matching
    resolution (``scale``); 0 disables."""
    speckle_range_px: int = 1
    """Disparity variation inside a speckle blob, pixels."""
    voxel_mm: float = 5.0
    """Voxel size of the fused cloud's down-sampling; 0 disables."""
    outlier_neighbors: int = 10
    """Statistical outlier removal: neighbours considered; 0 disables."""
    outlier_std_ratio: float = 2.0
    """Statistical outlier removal: standard-deviation multiplier."""
    normals: Literal["image", "open3d", "off"] = "image"
    """Normal estimation: ``image`` from the organised points of each disparity map (cross product
    of neighbouring pixels' points, averaged by the voxel filter; fast), ``open3d`` by a k-d tree
    search on the fused cloud (``normals_radius_mm``, ``normals_max_nn``; slow), or ``off`` (zeros)."""
    normals_radius_mm: float = 25.0
    """open3d normal estimation: search radius."""
    normals_max_nn: int = 20
    """open3d normal estimation: most neighbours used."""
    normals_max_jump_mm: float = 30.0
    """Image normals: neighbours farther apart than this (a depth edge) give no normal."""
    filter_cloud: bool = True
    """Run the open3d filters (voxel, outliers, normals) on the fused cloud; the ROI crop always runs."""

    def __post_init__(self) -> None:
        if not 0 < self.min_depth_mm < self.max_depth_mm:
            raise ValueError(
                f"need 0 < min_depth_mm < max_depth_mm, got {self.min_depth_mm}, {self.max_depth_mm}"
            )
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"block_size must be a positive odd number, got {self.block_size}")
        if self.p2 <= self.p1:
            raise ValueError(f"p2 must exceed p1, got p1={self.p1}, p2={self.p2}")
        if not 0.1 <= self.scale <= 1.0:
            raise ValueError(f"scale must be in [0.1, 1], got {self.scale}")
        if any(a >= b for a, b in zip(self.roi_min_mm, self.roi_max_mm, strict=True)):
            raise ValueError(
                f"roi_min_mm must be below roi_max_mm on every axis, got {self.roi_min_mm}, {self.roi_max_mm}"
            )


@dataclasses.dataclass(frozen=True, eq=False)
class PairCalibration:
    """Rectification of one stereo pair (see the module docstring for the frames).

    Attributes:
        left, right: the two cameras.
        R1, R2: (3, 3) rectifying rotations (left / right camera frame → rectified frame).
        P1, P2: (3, 4) rectified projection matrices (pixels; ``P2[0, 3] = -f B``).
        Q: (4, 4) disparity-to-depth matrix (mm).
        size: rectified image size ``(width, height)``.
        maps_left, maps_right: fixed-point ``remap`` maps for the images.
        src_left: (H, W, 2) float32 source pixel of every rectified left pixel, in the *original*
            (full-resolution) left image (for ground truth).
        focal_px: rectified focal length; baseline_mm: the baseline.
        T_world_rect: (4, 4) rectified-left frame → world.
        scale: matching resolution relative to the camera images (the images are resized by it
            before rectification; ``size``, ``P1``, ``P2``, ``Q`` and the maps are at that scale).
    """

    left: Camera
    right: Camera
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    size: tuple[int, int]
    maps_left: tuple[np.ndarray, np.ndarray]
    maps_right: tuple[np.ndarray, np.ndarray]
    src_left: np.ndarray
    focal_px: float
    baseline_mm: float
    T_world_rect: np.ndarray
    scale: float = 1.0

    @property
    def name(self) -> str:
        return f"{self.left.name}-{self.right.name}"


_CALIB_CACHE: dict[tuple[bytes, ...], PairCalibration] = {}


def _cam_key(c: Camera) -> bytes:
    return (
        c.K.tobytes()
        + c.dist.tobytes()
        + c.T_world_cam.tobytes()
        + np.asarray(c.image_size).tobytes()
    )


def _scaled_K(cam: Camera, scale: float) -> tuple[np.ndarray, tuple[int, int]]:
    """Intrinsics of the camera's image resized by ``scale`` (pixel centres kept aligned)."""
    if scale == 1.0:
        return cam.K, cam.image_size
    size = (round(cam.width * scale), round(cam.height * scale))
    sx, sy = size[0] / cam.width, size[1] / cam.height
    K = cam.K.copy()
    K[0] *= sx
    K[1] *= sy
    K[0, 2] = (cam.K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (cam.K[1, 2] + 0.5) * sy - 0.5
    return K, size


def calibrate_pair(
    left: Camera, right: Camera, *, alpha: float = 0.0, scale: float = 1.0
) -> PairCalibration:
    """Rectify a stereo pair (cached per camera parameters), matching at ``scale`` × resolution.

    Raises:
        StereoError: coincident optical centres, cameras facing apart, a pair that would be
            rectified vertically or with left and right swapped, different image sizes, or an
            empty valid region.
    """
    key = (_cam_key(left), _cam_key(right), np.float64([alpha, scale]).tobytes())
    if key in _CALIB_CACHE:
        return _CALIB_CACHE[key]
    name = f"pair ({left.name}, {right.name})"
    if left.image_size != right.image_size:
        raise StereoError(
            f"{name}: image sizes differ ({left.image_size} vs {right.image_size}); rectification needs equal sizes"
        )
    T_rl = right.T_cam_world @ left.T_world_cam  # left camera frame → right camera frame
    R, t = T_rl[:3, :3], T_rl[:3, 3]
    baseline = float(np.linalg.norm(t))
    if baseline < 1.0:
        raise StereoError(
            f"{name}: optical centres coincide (baseline {baseline:.3g} mm); stereo needs a baseline"
        )
    axis_cos = float(left.T_world_cam[:3, 2] @ right.T_world_cam[:3, 2])
    if axis_cos < 0.5:
        raise StereoError(
            f"{name}: the optical axes are {np.degrees(np.arccos(np.clip(axis_cos, -1, 1))):.0f}° apart; "
            f"cameras facing apart (or opposite) cannot be rectified — pair cameras that look the same way"
        )
    K1, size = _scaled_K(left, scale)
    K2, _ = _scaled_K(right, scale)
    R1, R2, P1, P2, Q, roi1, _roi2 = cv2.stereoRectify(
        K1,
        left.dist,
        K2,
        right.dist,
        size,
        R,
        t.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=alpha,
    )
    if abs(P2[1, 3]) > abs(P2[0, 3]):
        raise StereoError(
            f"{name}: the cameras are stacked vertically; only horizontal pairs are supported"
        )
    if P2[0, 3] > 0:
        raise StereoError(
            f"{name}: the right camera is on the left of the left one; swap the pair's order"
        )
    if not np.all(np.isfinite(Q)) or roi1[2] <= 0 or roi1[3] <= 0:
        raise StereoError(f"{name}: rectification failed (no valid region); check the calibration")
    m1 = cv2.initUndistortRectifyMap(K1, left.dist, R1, P1, size, cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(K2, right.dist, R2, P2, size, cv2.CV_32FC1)
    fixed1 = cv2.convertMaps(m1[0], m1[1], cv2.CV_16SC2)
    fixed2 = cv2.convertMaps(m2[0], m2[1], cv2.CV_16SC2)
    T_world_rect = left.T_world_cam.copy()
    T_world_rect[:3, :3] = left.T_world_cam[:3, :3] @ R1.T
    calib = PairCalibration(
        left=left,
        right=right,
        R1=R1,
        R2=R2,
        P1=P1,
        P2=P2,
        Q=Q,
        size=size,
        maps_left=fixed1,
        maps_right=fixed2,
        src_left=np.stack(
            [
                (m1[0] + 0.5) * (left.width / size[0]) - 0.5,
                (m1[1] + 0.5) * (left.height / size[1]) - 0.5,
            ],
            axis=-1,
        ).astype(np.float32),
        focal_px=float(P1[0, 0]),
        baseline_mm=float(-P2[0, 3] / P2[0, 0]),
        T_world_rect=T_world_rect,
        scale=float(scale),
    )
    if len(_CALIB_CACHE) > 16:
        _CALIB_CACHE.clear()
    _CALIB_CACHE[key] = calib
    return calib


def disparity_range(
    calib: PairCalibration, cfg: StereoConfig
) -> tuple[int, int, tuple[int, int, int, int]]:
    """Search range and matching window for a pair.

    Returns:
        ``(min_disparity, num_disparities, (x0, y0, x1, y1))``: the SGBM range (``num`` a multiple of
        16) and the rectified-left window (pixels, end exclusive) that sees the region of interest
        (the whole image when ``crop_to_roi`` is off).
    """
    fB = calib.focal_px * calib.baseline_mm
    W, H = calib.size
    z_lo, z_hi = cfg.min_depth_mm, cfg.max_depth_mm
    box = (0, 0, W, H)
    if cfg.crop_to_roi:
        lo, hi = np.asarray(cfg.roi_min_mm), np.asarray(cfg.roi_max_mm)
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        T_rect_world = np.linalg.inv(calib.T_world_rect)
        pr = corners @ T_rect_world[:3, :3].T + T_rect_world[:3, 3]
        z = pr[:, 2]
        if np.all(z > 1.0):
            z_lo, z_hi = max(z_lo, float(z.min())), min(z_hi, float(z.max()))
            uv = pr[:, :2] / z[:, None] * calib.focal_px + calib.P1[:2, 2]
            x0, y0 = np.floor(uv.min(0)).astype(int)
            x1, y1 = np.ceil(uv.max(0)).astype(int) + 1
            box = (max(0, x0), max(0, y0), min(W, x1), min(H, y1))
            if box[2] <= box[0] or box[3] <= box[1] or z_lo >= z_hi:
                box = (0, 0, 0, 0)
    d_min = max(0, int(np.floor(fB / z_hi)) - 1)
    d_max = int(np.ceil(fB / z_lo)) + 1
    num = max(16, int(np.ceil((d_max - d_min) / 16.0)) * 16)
    return d_min, num, box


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
    c0 = max(0, x0 - (d_min + num))  # right-image columns that the window's matches can reach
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
        src_l, calib.maps_left[0][y0:y1, c0:x1], calib.maps_left[1][y0:y1, c0:x1], cv2.INTER_LINEAR
    )
    rr = cv2.remap(
        src_r,
        calib.maps_right[0][y0:y1, c0:x1],
        calib.maps_right[1][y0:y1, c0:x1],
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
    off = x0 - c0
    disp, valid = disp[:, off:], valid[:, off:]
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


def rig_pairs(rig: Rig, cfg: StereoConfig | None = None) -> list[PairCalibration]:
    """Calibrations of every stereo pair of ``rig`` (cached), at ``cfg``'s alpha and scale."""
    cfg = StereoConfig() if cfg is None else cfg
    return [
        calibrate_pair(rig[a], rig[b], alpha=cfg.rectify_alpha, scale=cfg.scale)
        for a, b in rig.pairs
    ]
