"""Figures of upper-body tracking runs (matplotlib, Agg, PNG written atomically).

:func:`overlay_figure` draws each run's fitted skeleton (thorax line IJ → shoulders, each arm
shoulder → elbow → wrist → hand tip) over one camera's images of a few frames: one row per run,
one column per frame, the right arm orange and the left arm blue, each panel titled with the
fitted elbow flexions (a negative one is an arm bent backwards). Two rows — with and without
limits — are the seed paper's Figure 4 on the upper body.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from armtrack.plotting import pyplot, save_png

__all__ = ["overlay_figure", "skeleton_world"]

_ARM_COLOURS = ("#e8a33d", "#3d8fe8")


def skeleton_world(pose: Any, sizes: Any) -> dict[str, np.ndarray]:
    """Polylines (world mm) of a fitted frame: ``"trunk"`` ``(3, 3)`` (right shoulder, IJ, left
    shoulder) and ``"right"`` / ``"left"`` ``(4, 3)`` (shoulder, elbow, wrist, hand tip)."""
    from armtrack.tracker.fitting.upper_body import as_size_tensor, size_index
    from armtrack.tracker.fitting.upper_kinematics import forward_upper_body

    with torch.no_grad():
        s = as_size_tensor(sizes)
        p = forward_upper_body(pose.params, s)
        tip = p.wrist_mm + s[size_index("hand_length_mm")] * p.R_world_hand[..., :, 0]
    ij = p.T_world_thorax[:3, 3]
    out = {"trunk": torch.stack((p.shoulder_mm[0], ij, p.shoulder_mm[1])).numpy()}
    for i, side in enumerate(("right", "left")):
        out[side] = torch.stack((p.shoulder_mm[i], p.elbow_mm[i], p.wrist_mm[i], tip[i])).numpy()
    return out


def _chosen(poses: Sequence[Any], frames: Sequence[int]) -> list[int]:
    have = [p.frame for p in poses if np.isfinite(p.elbow_flexion_deg[0])]
    if frames:
        return [f for f in frames if f in have]
    if not have:
        return []
    n = len(have)
    return sorted({have[0], have[n // 3], have[(2 * n) // 3], have[-1]})


def overlay_figure(
    path: str | Path,
    sd: Any,
    rig: Any,
    runs: Sequence[tuple[str, Sequence[Any], Any]],
    frames: Sequence[int] = (),
    camera: str | None = None,
) -> Path:
    """Write the overlay figure (module docstring) to ``path``.

    Args:
        sd: the :class:`armtrack.tracker.synthetic.scene_dir.SceneDir` (its images).
        rig: the calibrated rig.
        runs: ``(label, poses, sizes)`` per row (:class:`~armtrack.tracker.fitting.upper_track.UpperFramePose` list).
        frames: the columns' frames (empty: four spread over the first run).
        camera: the camera drawn (default: the rig's first).
    """
    chosen = _chosen(runs[0][1], frames)
    cam = rig[camera] if camera is not None else rig.cameras[0]
    plt = pyplot()
    ncol = max(len(chosen), 1)
    fig, axes = plt.subplots(len(runs), ncol, figsize=(3.4 * ncol, 3.0 * len(runs)), squeeze=False)
    for r, (label, poses, sizes) in enumerate(runs):
        by_frame = {p.frame: p for p in poses}
        for c in range(ncol):
            ax = axes[r][c]
            ax.set_axis_off()
            if c >= len(chosen):
                continue
            f = chosen[c]
            img = sd.read_images(f, [cam.name])[cam.name]
            ax.imshow(img)
            pose = by_frame.get(f)
            title = f"{label}, frame {f}"
            if pose is not None and np.isfinite(pose.elbow_flexion_deg[0]):
                lines = skeleton_world(pose, sizes)
                allpts = []
                for key, colour in (
                    ("trunk", "#dddddd"),
                    ("right", _ARM_COLOURS[0]),
                    ("left", _ARM_COLOURS[1]),
                ):
                    uv, _ = cam.project(lines[key])
                    ax.plot(uv[:, 0], uv[:, 1], "-o", color=colour, lw=2.0, ms=3)
                    allpts.append(uv)
                uv = np.concatenate(allpts)
                lo, hi = uv.min(0) - 60, uv.max(0) + 60
                ax.set_xlim(max(lo[0], 0), min(hi[0], img.shape[1]))
                ax.set_ylim(min(hi[1], img.shape[0]), max(lo[1], 0))
                er, el = pose.elbow_flexion_deg
                title += f"\nflexion R {er:.0f}°, L {el:.0f}° ({pose.status})"
            ax.set_title(title, fontsize=8)
    fig.tight_layout()
    return save_png(fig, Path(path))
