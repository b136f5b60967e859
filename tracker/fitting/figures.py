"""Figures of a tracking run (matplotlib, Agg backend, PNG, written atomically).

* ``overlay_<frame:06d>.png`` — the fitted arm's capsule outlines and axis (and the true joints,
  when known) projected with the rig's cameras onto each camera's image of that frame;
* ``view3d.png`` — the fitted and true joint trajectories and a few fitted arm poses in 3-D;
* ``errors.png`` — twist error and elbow / wrist errors against frame, with the elbow flexion;
* :func:`comparison_figure` — with and without limits side by side (the seed paper's Figure 4):
  one camera's image of chosen frames with both fits drawn, and both twist-error curves.

World points are projected by :meth:`armtrack.tracker.sensing.cameras.Camera.project` (with distortion).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from armtrack.plotting import pyplot, save_png

__all__ = [
    "VIEW3D_COLOURS",
    "arm_outline_world",
    "comparison_figure",
    "flexion_side_world",
    "view3d_figure",
    "write_track_figures",
]

_FIT_COLOUR = "#e8a33d"
_TRUE_COLOUR = "#33c3f0"
_NOLIM_COLOUR = "#e0413a"
#: Trajectory colours of :func:`view3d_figure`, one per legend entry.
VIEW3D_COLOURS = {
    "fit elbow": _FIT_COLOUR,
    "fit wrist": "#b5338a",
    "true elbow": _TRUE_COLOUR,
    "true wrist": "#2a52be",
}


def arm_outline_world(
    pose: Mapping[str, Sequence[float]], body: Any, n: int = 24
) -> list[np.ndarray]:
    """Polylines (world mm) outlining the upper-arm and forearm capsules of a fitted pose.

    Args:
        pose: a record with ``shoulder_mm``, ``elbow_mm``, ``wrist_mm``.
        body: the :class:`armtrack.tracker.fitting.body.ArmBody`.
        n: points per circle.

    Returns:
        For each capsule: its axis and three rings (both ends and the middle), ``(k, 3)`` arrays.
    """
    out = []
    s, e, w = (
        np.asarray(pose[k], dtype=np.float64) for k in ("shoulder_mm", "elbow_mm", "wrist_mm")
    )
    for a, b, r in ((s, e, body.upper_arm.radius_mm), (e, w, body.forearm.radius_mm)):
        axis = b - a
        L = np.linalg.norm(axis)
        if not np.isfinite(L) or L < 1e-6:
            continue
        u = axis / L
        v = np.cross(u, [0.0, 0.0, 1.0])
        if np.linalg.norm(v) < 1e-6:
            v = np.cross(u, [1.0, 0.0, 0.0])
        v /= np.linalg.norm(v)
        wv = np.cross(u, v)
        out.append(np.stack([a, b]))
        phi = np.linspace(0, 2 * np.pi, n)
        for t in (0.0, 0.5, 1.0):
            c = a + t * axis
            out.append(c + r * (np.cos(phi)[:, None] * v + np.sin(phi)[:, None] * wv))
        for ang in (0.0, np.pi / 2, np.pi, 3 * np.pi / 2):
            off = r * (np.cos(ang) * v + np.sin(ang) * wv)
            out.append(np.stack([a + off, b + off]))
    return out


def flexion_side_world(q_wxyz: Sequence[float], T_world_thorax: np.ndarray) -> np.ndarray:
    """Unit vector (world) towards which the elbow bends for a positive flexion: ``−a3``.

    The forearm points along ``R (cos β, 0, −sin β)``, so a positive ``β`` bends it towards
    ``−a3 = −R e_z``; the half-turned solution flips this direction.
    """
    w, x, y, z = (float(c) for c in q_wxyz)
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return -(np.asarray(T_world_thorax)[:3, :3] @ R[:, 2])


def _draw_pose(
    ax: Any,
    cam: Any,
    pose: Mapping[str, Any],
    body: Any,
    colour: str,
    label: str,
    T_world_thorax: np.ndarray | None = None,
) -> np.ndarray:
    """Draw one pose; returns the pixel positions ``(k, 2)`` of what was drawn (for zooming)."""
    drawn = [np.zeros((0, 2))]
    first = True
    for line in arm_outline_world(pose, body):
        uv, z = cam.project(line)
        if np.all(z <= 0):
            continue
        ax.plot(uv[:, 0], uv[:, 1], color=colour, lw=1.0, alpha=0.9, label=label if first else None)
        drawn.append(uv[z > 0])
        first = False
    joints = np.array([pose[k] for k in ("shoulder_mm", "elbow_mm", "wrist_mm")], dtype=np.float64)
    if np.all(np.isfinite(joints)):
        uv, _ = cam.project(joints)
        ax.plot(uv[:, 0], uv[:, 1], "o-", color=colour, ms=4, lw=2.0)
        q = pose.get("shoulder_quaternion_wxyz")
        if q is not None and T_world_thorax is not None and np.all(np.isfinite(q)):
            d = flexion_side_world(q, T_world_thorax)
            seg = np.stack([joints[1], joints[1] + 150.0 * d])
            uv, _ = cam.project(seg)
            ax.annotate(
                "",
                xy=uv[1],
                xytext=uv[0],
                arrowprops={"arrowstyle": "->", "color": colour, "lw": 2.0},
            )
            drawn.append(uv)
    return np.concatenate(drawn)


def _zoom(ax: Any, cam: Any, pts: np.ndarray, margin_px: float = 60.0) -> None:
    """Frame the drawn arm (with a margin), inside the image; the whole image when nothing drew."""
    pts = pts[np.all(np.isfinite(pts), axis=1)] if len(pts) else pts
    if len(pts) == 0:
        ax.set_xlim(0, cam.width)
        ax.set_ylim(cam.height, 0)
        return
    lo = np.maximum(pts.min(0) - margin_px, 0.0)
    hi = np.minimum(pts.max(0) + margin_px, [cam.width, cam.height])
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(hi[1], lo[1])


def _truth_record(truth: Any, frame: int) -> dict[str, Any] | None:
    if truth is None:
        return None
    try:
        i = truth.index(frame)
    except KeyError:
        return None
    rec = {k: getattr(truth, k)[i] for k in ("shoulder_mm", "elbow_mm", "wrist_mm")}
    rec["shoulder_quaternion_wxyz"] = truth.shoulder_q[i]
    return rec


def _T(truth: Any, frame: int, default: np.ndarray | None) -> np.ndarray | None:
    if truth is not None:
        try:
            return truth.T_world_thorax[truth.index(frame)]
        except KeyError:
            pass
    return default


def _overlay_frames(poses: Sequence[Any], chosen: Sequence[int]) -> list[int]:
    frames = [p.frame for p in poses]
    if chosen:
        return [f for f in chosen if f in frames]
    if not frames:
        return []
    return sorted({frames[0], frames[len(frames) // 2], frames[-1]})


def write_track_figures(
    out: Path,
    sd: Any,
    rig: Any,
    body: Any,
    poses: Sequence[Any],
    truth: Any,
    metrics: Any,
    cfg: Any,
    T_default: np.ndarray | None = None,
) -> list[Path]:
    """Write the overlays, the 3-D view and the error plot of one run into ``out``; their paths.

    The arrows from the elbow show the side it bends towards (:func:`flexion_side_world`): the
    half-turned solution's arrow points the other way although its capsules cover the same pixels.
    """
    plt = pyplot()
    written: list[Path] = []
    by_frame = {p.frame: p for p in poses}
    for f in _overlay_frames(poses, cfg.overlay_frames):
        images = sd.read_images(f)
        cams = [c for c in rig.cameras if c.name in images]
        fig, axes = plt.subplots(1, len(cams), figsize=(4.0 * len(cams), 3.3), squeeze=False)
        p = by_frame[f]
        for ax, cam in zip(axes[0], cams, strict=True):
            ax.imshow(images[cam.name])
            tr = _truth_record(truth, f)
            T = _T(truth, f, T_default)
            drawn = [np.zeros((0, 2))]
            if tr is not None:
                drawn.append(_draw_pose(ax, cam, tr, body, _TRUE_COLOUR, "truth", T))
            drawn.append(_draw_pose(ax, cam, p.to_dict(), body, _FIT_COLOUR, "fit", T))
            _zoom(ax, cam, np.concatenate(drawn))
            ax.set_title(f"{cam.name}, frame {f}", fontsize=8)
            ax.axis("off")
        axes[0][0].legend(loc="lower left", fontsize=7)
        fig.suptitle(
            f"frame {f}: flexion {p.elbow_flexion_deg:.0f}°, status {p.status}, prior {cfg.fit.prior}",
            fontsize=9,
        )
        path = out / f"overlay_{f:06d}.png"
        save_png(fig, path)
        written.append(path)

    fig = view3d_figure(poses, truth, cfg.fit.prior)
    path = out / "view3d.png"
    save_png(fig, path)
    written.append(path)

    if metrics is not None and "per_frame" in metrics:
        written.append(_errors_figure(out / "errors.png", [(cfg.fit.prior, metrics, _FIT_COLOUR)]))
    return written


def view3d_figure(poses: Sequence[Any], truth: Any, prior: str) -> Any:
    """The 3-D view of a run (``view3d.png``): fitted and true elbow and wrist trajectories.

    Each trajectory has its own colour (:data:`VIEW3D_COLOURS`; fitted solid, true dashed) and a
    legend entry; a few fitted arm poses (shoulder, elbow, wrist) are drawn in grey.

    Args:
        poses: the run's frame poses (``shoulder_mm``, ``elbow_mm``, ``wrist_mm``, world mm).
        truth: the scene truth (``elbow_mm``, ``wrist_mm`` arrays ``(F, 3)``), or ``None``.
        prior: ``fit.prior`` of the run, for the title.

    Returns:
        The matplotlib figure (the caller saves and closes it).
    """
    plt = pyplot()
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    for key in ("elbow_mm", "wrist_mm"):
        joint = key[:-3]
        est = np.array([getattr(p, key) for p in poses], dtype=np.float64)
        ax.plot(
            est[:, 0],
            est[:, 1],
            est[:, 2],
            "-",
            color=VIEW3D_COLOURS[f"fit {joint}"],
            lw=1.5,
            label=f"fit {joint}",
        )
        if truth is not None:
            ax.plot(
                *getattr(truth, key).T,
                "--",
                color=VIEW3D_COLOURS[f"true {joint}"],
                lw=1.0,
                label=f"true {joint}",
            )
    for p in poses[:: max(len(poses) // 6, 1)]:
        j = np.array([p.shoulder_mm, p.elbow_mm, p.wrist_mm])
        ax.plot(j[:, 0], j[:, 1], j[:, 2], "o-", color="0.3", ms=3, lw=1)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.legend(fontsize=7)
    ax.set_title(f"trajectories (prior {prior})", fontsize=9)
    return fig


def _errors_figure(path: Path, runs: Sequence[tuple[str, Mapping[str, Any], str]]) -> Path:
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(7, 6.5), sharex=True)
    for name, m, colour in runs:
        pf = m["per_frame"]
        axes[0].plot(pf["frame"], pf["twist_error_deg"], color=colour, label=name)
        axes[1].plot(pf["frame"], pf["wrist_error_mm"], color=colour, label=f"wrist, {name}")
        axes[1].plot(pf["frame"], pf["elbow_error_mm"], ":", color=colour, label=f"elbow, {name}")
        axes[2].plot(pf["frame"], pf["elbow_flexion_deg"], color=colour, label=f"fit, {name}")
    pf = runs[0][1]["per_frame"]
    axes[2].plot(pf["frame"], pf["true_elbow_flexion_deg"], "--", color="k", lw=1, label="true")
    axes[0].axhline(90, color="0.6", lw=0.8, ls="--")
    axes[0].set_ylabel("twist error (°)")
    axes[1].set_ylabel("joint error (mm)")
    axes[2].set_ylabel("elbow flexion (°)")
    axes[2].axhline(0, color="0.6", lw=0.8)
    axes[2].set_xlabel("frame")
    for ax in axes:
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    save_png(fig, path)
    return path


def _widest_view(rig: Any, poses: Sequence[Any]) -> Any:
    """The camera in which the fitted arm looks longest (summed over frames): the clearest view."""
    best, best_len = rig.cameras[0], -1.0
    for cam in rig.cameras:
        total = 0.0
        for p in poses:
            j = np.array([p.shoulder_mm, p.elbow_mm, p.wrist_mm], dtype=np.float64)
            if not np.all(np.isfinite(j)):
                continue
            uv, z = cam.project(j)
            if np.all(z > 0):
                total += float(np.linalg.norm(np.diff(uv, axis=0), axis=1).sum())
        if total > best_len:
            best, best_len = cam, total
    return best


def comparison_figure(
    path: Path,
    sd: Any,
    rig: Any,
    body: Any,
    with_limits: Sequence[Any],
    without_limits: Sequence[Any],
    truth: Any,
    frames: Sequence[int],
    camera: str | None = None,
    T_default: np.ndarray | None = None,
) -> Path:
    """With and without limits side by side on one camera's images of ``frames`` (seed paper, Fig. 4).

    Row 1 without limits, row 2 with; the true arm in blue. The arrows from the elbow show the
    side it bends towards: on the half-turned solution it points away from the true one although
    the capsules cover the same pixels. ``camera`` defaults to the view where the arm looks longest.
    """
    plt = pyplot()
    cam = rig[camera] if camera else _widest_view(rig, with_limits)
    a = {p.frame: p for p in with_limits}
    b = {p.frame: p for p in without_limits}
    frames = [f for f in frames if f in a and f in b]
    fig, axes = plt.subplots(2, len(frames), figsize=(3.2 * len(frames), 5.2), squeeze=False)
    for j, f in enumerate(frames):
        img = sd.read_images(f, [cam.name])[cam.name]
        for i, (poses, colour, name) in enumerate(
            ((b, _NOLIM_COLOUR, "without limits"), (a, _FIT_COLOUR, "with limits"))
        ):
            ax = axes[i][j]
            ax.imshow(img)
            T = _T(truth, f, T_default)
            tr = _truth_record(truth, f)
            drawn = [np.zeros((0, 2))]
            if tr is not None:
                drawn.append(_draw_pose(ax, cam, tr, body, _TRUE_COLOUR, "truth", T))
            drawn.append(_draw_pose(ax, cam, poses[f].to_dict(), body, colour, name, T))
            flex = poses[f].elbow_flexion_deg
            txt = f"{flex:.0f}°" if math.isfinite(flex) else "n/a"
            ax.set_title(f"{name}\nframe {f}: flexion {txt}", fontsize=8)
            _zoom(ax, cam, np.concatenate(drawn))
            ax.axis("off")
    axes[0][0].legend(loc="lower left", fontsize=6)
    save_png(fig, path)
    return path
