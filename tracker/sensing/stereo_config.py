"""Stereo matching, fusion and point-cloud filtering parameters, and the stereo error type."""

from __future__ import annotations

from typing import Literal

from pydantic.dataclasses import dataclass as pydantic_dataclass

from armtrack.config import STRICT_FINITE
from armtrack.errors import InputError

__all__ = ["StereoConfig", "StereoError"]


class StereoError(InputError):
    """A stereo pair that cannot be rectified or matched; the message names the pair."""


@pydantic_dataclass(config=STRICT_FINITE)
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
    half size before rectification: 4× fewer pixels and half the disparities to search)."""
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
