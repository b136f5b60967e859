"""An overlay video of tracked upper-body runs: the fitted body drawn over one camera's images.

Each frame of the video is one panel per run, side by side (with and without limits, say), each
the camera's image with the fitted body projected by the scene's calibration
(:meth:`armtrack.tracker.sensing.cameras.Camera.project`, lens distortion included):

* the **silhouette of every part of the surface model** (torso ellipsoid, girdle, neck, head,
  upper arms, forearms, hand slabs; :func:`armtrack.tracker.viewers.run.part_outline_points`),
  filled translucent and outlined: the convex hull of the part's projected surface samples;
* the **joint skeleton** on top: IJ to the shoulders, shoulder → elbow → wrist → hand tip, the
  joints as dots; right arm orange, left arm blue, trunk grey;
* a **caption**: the run's label (and its inverted-arm rate when ``metrics.json`` scored it),
  the frame, the tracker's status and the fitted elbow flexions, flagged ``BACKWARDS`` when one
  is below :data:`armtrack.tracker.fitting.upper_metrics.BACKWARDS_ELBOW_DEG` (read from the
  pose, not the truth).

:func:`write_overlay` encodes the panels with OpenCV's ``VideoWriter`` (MPEG-4 Part 2, fourcc
``mp4v``) into a temporary file beside the output, renamed when complete, so a failed run never
leaves a complete-looking video.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from armtrack.errors import ArmtrackError, InputError
from armtrack.tracker.viewers.run import TrackedRun, first_scene, part_outline_points

__all__ = ["draw_body", "project_points", "render_panel", "write_overlay"]

log = logging.getLogger(__name__)

#: BGR colours of the trunk, the right arm and the left arm.
COLOURS = {"trunk": (215, 215, 215), "right": (61, 163, 232), "left": (232, 143, 61)}
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX


def project_points(cam: Any, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(uv (N, 2) pixels, in_front (N,) bool)`` of world points ``(N, 3)`` mm in ``cam``
    (the project's camera model, distortion included)."""
    uv, depth = cam.project(np.asarray(points_mm, dtype=np.float64))
    return uv, depth > 1.0


def draw_body(img: np.ndarray, cam: Any, body: Any, scale: float = 1.0) -> np.ndarray:
    """Draw ``body`` (:class:`armtrack.tracker.viewers.run.BodyFrame`) seen by ``cam`` onto the
    BGR ``img`` (``cam``'s image resized by ``scale``), in place; returns ``img``.

    Parts with a sample behind the camera are left out (their outline would be meaningless).
    """
    import cv2

    layer = img.copy()
    outlines = []
    for group, pts in part_outline_points(body):
        uv, front = project_points(cam, pts)
        if not front.all():
            continue
        hull = cv2.convexHull((uv * scale).astype(np.float32)).round().astype(np.int32)
        cv2.fillConvexPoly(layer, hull, COLOURS[group], lineType=cv2.LINE_AA)
        outlines.append((group, hull))
    cv2.addWeighted(layer, 0.35, img, 0.65, 0.0, dst=img)
    for group, hull in outlines:
        cv2.polylines(img, [hull], True, COLOURS[group], 1, cv2.LINE_AA)
    thick = max(1, round(2 * scale))
    for group, line in body.skeleton().items():
        uv, front = project_points(cam, line)
        if not front.all():
            continue
        p = (uv * scale).round().astype(np.int32)
        cv2.polylines(img, [p], False, COLOURS[group], thick, cv2.LINE_AA)
        for q in p:
            cv2.circle(img, (int(q[0]), int(q[1])), thick + 1, (255, 255, 255), -1, cv2.LINE_AA)
    return img


def _caption(run: TrackedRun, frame: int) -> list[str]:
    from armtrack.tracker.fitting.upper_metrics import BACKWARDS_ELBOW_DEG

    head = run.label
    rate = run.inverted_rate()
    if rate is not None:
        head += f"  (inverted {100 * rate:.0f}% of frames)"
    line = f"frame {frame}  {run.status.get(frame, 'not tracked')}"
    el = run.elbow_deg.get(frame)
    if el is not None:
        line += f"  elbow R {el[0]:.0f} L {el[1]:.0f} deg"
        if np.any(el < BACKWARDS_ELBOW_DEG):
            line += "  BACKWARDS"
    return [head, line]


def render_panel(
    run: TrackedRun, frame: int, cam: Any, image: np.ndarray | None, scale: float
) -> np.ndarray:
    """One panel: ``image`` (BGR, ``cam``'s size; ``None``: black) resized by ``scale``, the
    run's body of ``frame`` drawn on it (when it has a pose) and the caption on top."""
    import cv2

    w, h = _panel_size(cam, scale)
    if image is None:
        img = np.zeros((h, w, 3), np.uint8)
    else:
        img = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    body = run.body.get(frame)
    if body is not None:
        draw_body(img, cam, body, w / cam.width)
    size = 0.38 if h < 360 else 0.5
    lines = _caption(run, frame)
    step = int(22 * size / 0.38)
    band = img[: step * len(lines) + 4]
    band[:] = (band * 0.45).astype(np.uint8)
    for i, text in enumerate(lines):
        cv2.putText(
            img, text, (4, step * (i + 1) - 4), _FONT, size, (255, 255, 255), 1, cv2.LINE_AA
        )
    return img


def _panel_size(cam: Any, scale: float) -> tuple[int, int]:
    """Even ``(width, height)`` of a panel (the encoders want even sizes)."""
    return 2 * max(1, round(cam.width * scale / 2)), 2 * max(1, round(cam.height * scale / 2))


def write_overlay(
    runs: Sequence[TrackedRun],
    out: str | Path,
    *,
    camera: str | None = None,
    fps: float | None = None,
    scale: float = 0.5,
) -> Path:
    """Write the overlay video (module docstring) of ``runs`` to ``out`` (``.mp4``).

    Args:
        runs: the panels, left to right; the images and the camera are the first run's scene's.
        camera: the camera drawn (default: the rig's first).
        fps: frames per second (default: the first run's, from its scene).
        scale: the panels' size relative to the camera's image.

    Returns:
        ``out`` as a :class:`Path`; its frames are the union of the runs' frames.

    Raises:
        InputError: no runs, an unknown camera, a non-positive fps or scale, a first run whose
            scene folder was not found.
        ArmtrackError: OpenCV cannot write an MPEG-4 video here.
    """
    import cv2

    sd, rig = first_scene(runs, "draw")
    first = runs[0]
    rate = first.fps if fps is None else fps
    if not (np.isfinite(rate) and rate > 0) or not (np.isfinite(scale) and scale > 0):
        raise InputError(f"--fps and the scale must be positive, got fps {rate}, scale {scale}")
    if camera is not None and camera not in rig.names:
        raise InputError(f"--camera {camera!r}: not in the rig; cameras are {', '.join(rig.names)}")
    cam = rig[camera] if camera is not None else rig.cameras[0]
    w, h = _panel_size(cam, scale)
    frames = sorted({f for r in runs for f in r.frames})
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        tmp = tmp_dir / "video.mp4"
        writer = cv2.VideoWriter(
            str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(rate), (w * len(runs), h)
        )
        if not writer.isOpened():
            raise ArmtrackError(
                f"{out}: OpenCV cannot write an MPEG-4 (mp4v) video here; check the disk and "
                "that opencv was built with its video I/O"
            )
        try:
            for f in frames:
                path = sd.image_path(cam.name, f)
                image = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
                panels = [render_panel(r, f, cam, image, scale) for r in runs]
                writer.write(np.concatenate(panels, axis=1))
        finally:
            writer.release()
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise ArmtrackError(f"{out}: OpenCV wrote no video; check the disk")
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    log.info("wrote %s: %d frame(s), %d panel(s) of %dx%d", out, len(frames), len(runs), w, h)
    return out
