"""A tracked upper-body run folder read for the viewers: poses posed again, scene, clouds, metrics.

:func:`read_run` reads ``RUN/poses.json`` (through
:func:`armtrack.tracker.exports.upper.read_upper_poses`, which checks it), poses every frame that
has a pose again with :func:`armtrack.tracker.fitting.upper_kinematics.forward_upper_body` and
keeps the surface model's primitives (:func:`armtrack.tracker.fitting.upper_surface.part_shapes`),
so the overlay and the rerun recording draw the very body the tracker fitted. The scene folder is
poses.json's ``scene`` (as written, else relative to the run's parent folders) or the one given;
the clouds are ``RUN/clouds/`` or, for a with/without-limits comparison whose runs share them,
``RUN/../clouds/``. Nothing here opens ``truth.json``: :func:`truth_joints` does, for scoring
displays only.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from armtrack.errors import InputError

__all__ = [
    "BodyFrame",
    "TrackedRun",
    "first_scene",
    "part_outline_points",
    "read_run",
    "truth_joints",
]

log = logging.getLogger(__name__)

#: Unit directions (``(N, 3)``) on which a convex part's surface is sampled for its outline.
_N_DIRECTIONS = 96


@dataclass(frozen=True)
class BodyFrame:
    """One posed frame's geometry, world mm, numpy float64.

    Attributes:
        joints_mm: ``(6, 3)`` shoulder, elbow, wrist of the right then the left arm.
        hand_tip_mm: ``(2, 3)`` wrist + hand length along the hand's x, right then left.
        ij_mm: ``(3,)`` the thorax origin (IJ).
        torso_centre, torso_R, torso_axes: the torso ellipsoid (centre, axes as columns,
            semi-axes).
        cap_a, cap_b, cap_r: ``(7, 3)``, ``(7, 3)``, ``(7,)`` capsules: girdle, neck, head
            (zero length), right upper arm, right forearm, left upper arm, left forearm.
        hand_centre, hand_R: ``(2, 3)``, ``(2, 3, 3)`` the hand slabs; ``hand_half`` ``(3,)``
            their half length, half width (the rectangle) and radius.
    """

    joints_mm: np.ndarray
    hand_tip_mm: np.ndarray
    ij_mm: np.ndarray
    torso_centre: np.ndarray
    torso_R: np.ndarray
    torso_axes: np.ndarray
    cap_a: np.ndarray
    cap_b: np.ndarray
    cap_r: np.ndarray
    hand_centre: np.ndarray
    hand_R: np.ndarray
    hand_half: np.ndarray

    def skeleton(self) -> dict[str, np.ndarray]:
        """Polylines: ``"trunk"`` ``(3, 3)`` right shoulder → IJ → left shoulder, ``"right"`` /
        ``"left"`` ``(4, 3)`` shoulder → elbow → wrist → hand tip."""
        j = self.joints_mm
        return {
            "trunk": np.stack((j[0], self.ij_mm, j[3])),
            "right": np.concatenate((j[0:3], self.hand_tip_mm[:1])),
            "left": np.concatenate((j[3:6], self.hand_tip_mm[1:])),
        }


@dataclass(frozen=True)
class TrackedRun:
    """A run folder of ``armtrack track --body upper`` (module docstring).

    Attributes:
        root: the run folder; ``label``: its name in captions (default the folder's name).
        scene_dir: the scene folder (images, calibration), or ``None`` when not found.
        frames: the frame numbers of poses.json, increasing; ``status``: the tracker's status
            per frame; ``body``: frame → :class:`BodyFrame` for the frames with a pose.
        elbow_deg: frame → ``(2,)`` fitted elbow flexions (right, left) for those frames.
        metrics: ``metrics.json`` (scored against the truth), or ``None``.
        clouds_dir: the folder of ``<frame:06d>.ply`` body clouds, or ``None``.
        use_limits: poses.json's ``use_limits``.
        fps: frames per second (the scene's ``truth.json`` ``fps``, else 30, as the exports).
    """

    root: Path
    label: str
    scene_dir: Path | None
    frames: tuple[int, ...]
    status: dict[int, str]
    body: dict[int, BodyFrame]
    elbow_deg: dict[int, np.ndarray]
    metrics: dict[str, Any] | None
    clouds_dir: Path | None
    use_limits: bool | None
    fps: float

    def inverted_rate(self) -> float | None:
        """``metrics.json``'s rate of inverted arms (half-turned or bent backwards), if scored."""
        inv = (self.metrics or {}).get("inverted")
        rate = inv.get("rate") if isinstance(inv, dict) else None
        return float(rate) if isinstance(rate, int | float) else None

    def cloud(self, frame: int) -> np.ndarray | None:
        """``(N, 3)`` float32 body cloud of ``frame`` (world mm), or ``None`` when not cached."""
        if self.clouds_dir is None:
            return None
        path = self.clouds_dir / f"{frame:06d}.ply"
        if not path.is_file():
            return None
        from armtrack.tracker.sensing.pointcloud import read_ply

        return read_ply(str(path))[0]


def _find_scene(recorded: Any, run: Path) -> Path | None:
    if not isinstance(recorded, str) or not recorded:
        return None
    p = Path(recorded)
    candidates = [p] if p.is_absolute() else [p, *(d / p for d in run.resolve().parents)]
    for c in candidates:
        if (c / "calibration.yaml").is_file():
            return c
    return None


def read_run(
    run_dir: str | Path, *, label: str | None = None, scene_dir: str | Path | None = None
) -> TrackedRun:
    """Read a run folder (module docstring).

    Args:
        run_dir: the folder ``armtrack track --body upper`` wrote (or its ``poses.json``).
        label: the caption's name (default: the folder's name).
        scene_dir: the scene folder, instead of the one poses.json records.

    Raises:
        InputError: what :func:`armtrack.tracker.exports.upper.read_upper_poses` raises (no,
            or a damaged, poses.json); a ``scene_dir`` given without ``calibration.yaml``; an
            unreadable ``metrics.json``.
    """
    import cv2
    import torch

    from armtrack.tracker.exports.upper import read_upper_poses
    from armtrack.tracker.fitting.upper_kinematics import UpperBodyParams, forward_upper_body
    from armtrack.tracker.fitting.upper_surface import part_shapes

    root = Path(run_dir)
    if root.name == "poses.json":
        root = root.parent
    up = read_upper_poses(root)
    doc = json.loads((root / "poses.json").read_text(encoding="utf-8"))
    if scene_dir is not None:
        scene: Path | None = Path(scene_dir)
        if not (scene / "calibration.yaml").is_file():
            raise InputError(
                f"{scene}: no calibration.yaml; pass the scene folder the run was tracked from"
            )
    else:
        scene = _find_scene(doc.get("scene"), root)
        if scene is None:
            log.warning("%s: scene folder %r not found; pass it", root, doc.get("scene"))
    metrics = None
    if (root / "metrics.json").is_file():
        try:
            metrics = json.loads((root / "metrics.json").read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise InputError(f"{root / 'metrics.json'}: not JSON ({err}); track again") from None
    fps = up.fps
    if up.fps_source == "default" and scene is not None and (scene / "truth.json").is_file():
        try:  # the frame rate only (the exports' rule, with the scene found here)
            value = float(json.loads((scene / "truth.json").read_text(encoding="utf-8"))["fps"])
            fps = value if np.isfinite(value) and value > 0 else fps
        except (ValueError, KeyError, TypeError, OSError):
            pass
    clouds = next((d for d in (root / "clouds", root.parent / "clouds") if d.is_dir()), None)
    has = np.flatnonzero(up.has_pose)
    rotvec = np.stack([cv2.Rodrigues(up.R_world_thorax[i])[0][:, 0] for i in has])
    T = torch.from_numpy
    with torch.no_grad():
        pose = forward_upper_body(
            UpperBodyParams(
                T(rotvec),
                T(up.thorax_mm[has]),
                T(up.shoulder_q[has]),
                T(np.deg2rad(up.elbow_deg[has])),
                T(np.deg2rad(up.pronation_deg[has])),
            ),
            up.sizes,
        )
        shapes = part_shapes(pose)
    sh = {k: v.numpy() for k, v in vars(shapes).items()}
    body = {}
    for k, i in enumerate(has):
        body[int(up.frames[i])] = BodyFrame(
            joints_mm=up.joints_mm[i],
            hand_tip_mm=up.hand_tip_mm[i],
            ij_mm=up.thorax_mm[i],
            torso_centre=sh["torso_centre"][k],
            torso_R=sh["torso_R"][k],
            torso_axes=sh["torso_axes"][k],
            cap_a=sh["cap_a"][k],
            cap_b=sh["cap_b"][k],
            cap_r=sh["cap_r"][k],
            hand_centre=sh["hand_centre"][k],
            hand_R=sh["hand_R"][k],
            hand_half=sh["hand_half"][k],
        )
    use = doc.get("use_limits")
    return TrackedRun(
        root=root,
        label=label if label is not None else root.name,
        scene_dir=scene,
        frames=tuple(int(f) for f in up.frames),
        status={int(f): s for f, s in zip(up.frames, up.status, strict=True)},
        body=body,
        elbow_deg={int(up.frames[i]): up.elbow_deg[i] for i in has},
        metrics=metrics,
        clouds_dir=clouds,
        use_limits=use if isinstance(use, bool) else None,
        fps=fps,
    )


def first_scene(runs: list[TrackedRun] | tuple[TrackedRun, ...], what: str) -> tuple[Any, Any]:
    """The scene folder (:class:`~armtrack.tracker.synthetic.scene_dir.SceneDir`) and rig of the
    first of ``runs``, whose cameras and images the viewers show (``what``: the action, for the
    message).

    Raises:
        InputError: no runs, or a first run whose scene folder was not found.
    """
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    if not runs:
        raise InputError(f"no runs to {what}; pass at least one run folder")
    first = runs[0]
    if first.scene_dir is None:
        raise InputError(
            f"{first.root}: its scene folder was not found; pass it (--scene SCENE_DIR)"
        )
    sd = SceneDir(first.scene_dir)
    return sd, sd.rig()


def _directions(n: int = _N_DIRECTIONS) -> np.ndarray:
    """``(n, 3)`` near-uniform unit vectors (a Fibonacci sphere)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack((r * np.cos(phi), r * np.sin(phi), z), -1)


def part_outline_points(b: BodyFrame) -> list[tuple[str, np.ndarray]]:
    """Surface points (world mm) of each part, whose projections' convex hull is the part's
    silhouette: every part is convex (ellipsoid, capsules, sphere, swept rectangles), and the
    perspective image of a convex body is the convex hull of its surface's image.

    Returns:
        ``(group, (N, 3) points)`` per part, torso first; ``group`` is ``"trunk"``,
        ``"right"`` or ``"left"`` (the colour).
    """
    d = _directions()
    out = [("trunk", b.torso_centre + (d * b.torso_axes) @ b.torso_R.T)]
    groups = ("trunk", "trunk", "trunk", "right", "right", "left", "left")
    for k, g in enumerate(groups):
        ends = np.concatenate((b.cap_a[k] + b.cap_r[k] * d, b.cap_b[k] + b.cap_r[k] * d))
        out.append((g, ends))
    hl, hw, hr = b.hand_half
    corners = np.array([[sx * hl, 0.0, sz * hw] for sx in (-1, 1) for sz in (-1, 1)])
    for s, g in enumerate(("right", "left")):
        c = b.hand_centre[s] + corners @ b.hand_R[s].T
        out.append((g, (c[:, None, :] + hr * d[None]).reshape(-1, 3)))
    return out


def truth_joints(run: TrackedRun) -> dict[int, np.ndarray]:
    """frame → ``(6, 3)`` the true joints (world mm) of the run's frames, from the scene's
    ``truth.json`` (empty when there is none). For scoring displays only: nothing tracked reads
    it."""
    if run.scene_dir is None or not (run.scene_dir / "truth.json").is_file():
        return {}
    from armtrack.tracker.stages.upper_track import truth_track
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    track, _ = truth_track(SceneDir(run.scene_dir), list(run.frames))
    J = track.joints_mm
    return {f: J[k] for k, f in enumerate(run.frames) if np.isfinite(J[k]).all()}
