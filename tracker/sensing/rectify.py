"""Stereo pair rectification, and the disparity search range a pair needs.

Conventions are those of :mod:`armtrack.tracker.sensing.cameras` (OpenCV camera frames,
``T_world_cam``, mm). For a pair ``(left, right)`` :func:`calibrate_pair` runs
``cv2.stereoRectify`` (horizontal, ``CALIB_ZERO_DISPARITY``) and caches the
``initUndistortRectifyMap`` maps. The **rectified left frame** is the left camera frame rotated by
``R1`` (``p_rect = R1 p_left``); ``P1`` / ``P2`` are the rectified projections and ``Q`` maps
``(u, v, disparity, 1)`` to homogeneous rectified-left points in mm. Disparities are in pixels,
``d = u_left - u_right > 0``; the rectified z-depth is ``z = f B / d``.

:func:`disparity_range` derives a pair's search range from the depths of the region of interest
clipped to the working depth range; :func:`check_pair_range` refuses a pair whose range does not
fit in its image (a wide baseline at a low resolution), which :func:`rig_pairs` runs for every pair
of a rig before any matching.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from armtrack.tracker.sensing.cameras import Camera, Rig
from armtrack.tracker.sensing.stereo_config import StereoConfig, StereoError

__all__ = [
    "PairCalibration",
    "calibrate_pair",
    "check_pair_range",
    "disparity_range",
    "rig_pairs",
]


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


def _depth_window(
    calib: PairCalibration, cfg: StereoConfig
) -> tuple[float, float, tuple[int, int, int, int]]:
    """Depths ``(z_lo, z_hi)`` (mm) to search and the rectified-left window that sees the ROI."""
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
    return z_lo, z_hi, box


def _search_range(fB: float, z_lo: float, z_hi: float) -> tuple[int, int]:
    """SGBM ``(min_disparity, num_disparities)`` covering depths ``z_lo … z_hi`` for ``f B``."""
    d_min = max(0, int(np.floor(fB / z_hi)) - 1)
    d_max = int(np.ceil(fB / z_lo)) + 1
    return d_min, max(16, int(np.ceil((d_max - d_min) / 16.0)) * 16)


def disparity_range(
    calib: PairCalibration, cfg: StereoConfig
) -> tuple[int, int, tuple[int, int, int, int]]:
    """Search range and matching window for a pair.

    Returns:
        ``(min_disparity, num_disparities, (x0, y0, x1, y1))``: the SGBM range (``num`` a multiple of
        16) and the rectified-left window (pixels, end exclusive) that sees the region of interest
        (the whole image when ``crop_to_roi`` is off).
    """
    z_lo, z_hi, box = _depth_window(calib, cfg)
    d_min, num = _search_range(calib.focal_px * calib.baseline_mm, z_lo, z_hi)
    return d_min, num, box


def _min_match_width(cfg: StereoConfig, d_min: int, num: int) -> int:
    """Narrowest rectified strip (pixels) ``cv2.StereoSGBM`` accepts for this search range."""
    margin = cfg.block_size // 2 if cfg.mode in ("sgbm", "hh") else 0
    return d_min + num + margin + 1


def check_pair_range(calib: PairCalibration, cfg: StereoConfig) -> None:
    """Refuse a pair whose disparity search range does not fit in its rectified image width.

    Wide baselines and near working depths need disparities ``f B / z`` larger than the image
    is wide; OpenCV then fails with an allocation error instead of saying so.

    Raises:
        StereoError: the range does not fit; the message gives the largest baseline that does
            at this resolution (``scale``) and depth range.
    """
    d_min, num, _ = disparity_range(calib, cfg)
    W = calib.size[0]
    if _min_match_width(cfg, d_min, num) <= W:
        return
    z_lo, z_hi, _ = _depth_window(calib, cfg)
    best = next(
        (
            b
            for b in range(int(calib.baseline_mm), 0, -1)
            if _min_match_width(cfg, *_search_range(calib.focal_px * b, z_lo, z_hi)) <= W
        ),
        None,
    )
    fix = (
        f"the largest baseline that fits at this focal length ({calib.focal_px:.0f} px) is "
        f"about {best} mm"
        if best is not None
        else "no baseline works here"
    )
    raise StereoError(
        f"pair ({calib.left.name}, {calib.right.name}): baseline {calib.baseline_mm:.0f} mm needs "
        f"a disparity search up to {d_min + num} px at depths {z_lo:.0f}–{z_hi:.0f} mm, more than the "
        f"{W} px wide rectified image ({calib.left.width} px × scale {calib.scale:g}); {fix} — "
        "move the cameras closer together, or raise min_depth_mm or scale"
    )


def rig_pairs(rig: Rig, cfg: StereoConfig | None = None) -> list[PairCalibration]:
    """Calibrations of every stereo pair of ``rig`` (cached), at ``cfg``'s alpha and scale.

    Raises:
        StereoError: a pair cannot be rectified, or its disparity range does not fit in its
            image width (:func:`check_pair_range`).
    """
    cfg = StereoConfig() if cfg is None else cfg
    calibs = [
        calibrate_pair(rig[a], rig[b], alpha=cfg.rectify_alpha, scale=cfg.scale)
        for a, b in rig.pairs
    ]
    for calib in calibs:
        check_pair_range(calib, cfg)
    return calibs
