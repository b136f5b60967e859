"""Synthetic scenes: a rig, a body, its placement and a keyframed motion, in one YAML file.

A scene file (``sample_scenes/*/scene.yaml``; the fields are :class:`SceneConfig`'s) is loaded
strictly — unknown keys and impossible values are a :class:`armtrack.config.ConfigError` naming
the file and the field — and resolved into a :class:`Scene`: the rig and the body read, the
thorax placed in the world. Paths inside a scene file (``rig``, ``body``) are tried relative to
the scene file's folder first, then to the repository root.

World frame (that of :mod:`armtrack.tracker.sensing.cameras`): mm, **Z up**, the subject faces **+Y**, its right
is **+X**; the origin is near the right shoulder. With the default ``placement`` the thorax's
X (forward), Y (up), Z (right) are the world's +Y, +Z, +X and the shoulder (glenohumeral centre)
is at the origin. A motion may leave the body's joint range: it still renders.

Example:
    >>> scene = scene_from_mapping({"n_frames": 2, "rig": "configs/rigs/tiny.yaml"})
    >>> scene.pose(0).shoulder_mm.round().abs().tolist()
    [[0.0, 0.0, 0.0]]
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass

from armtrack.config import STRICT_FINITE, ConfigError, apply_overrides, config_to_dict, load_config
from armtrack.fileio import atomic_write
from armtrack.resources import portable, resolve_path
from armtrack.tracker.fitting.body import ArmBody, load_body
from armtrack.tracker.fitting.kinematics import ArmPose, forward_kinematics
from armtrack.tracker.fitting.primitives import body_primitives
from armtrack.tracker.sensing.cameras import Rig, load_rig
from armtrack.tracker.synthetic.motion import (
    MotionConfig,
    MotionSamples,
    quaternion_to_swing_twist,
    sample_motion,
)
from armtrack.tracker.synthetic.render import BackgroundConfig, View, render_views

__all__ = [
    "DEFAULT_BODY",
    "DEFAULT_RIG",
    "Placement",
    "RenderResult",
    "Scene",
    "SceneConfig",
    "load_scene",
    "placement_to_T_world_thorax",
    "render_scene",
    "save_scene",
    "scene_from_mapping",
]

log = logging.getLogger(__name__)

DEFAULT_RIG = "configs/rigs/default.yaml"
DEFAULT_BODY = "configs/body/default.yaml"

#: Thorax axes (X forward, Y up, Z right) in the world (Z up, facing +Y, right +X), yaw 0.
R_WORLD_THORAX_0 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

NonNeg = Annotated[float, Field(ge=0.0)]


@dataclass(config=STRICT_FINITE)
class Placement:
    """Where the body stands: its shoulder's position and a turn about the vertical."""

    shoulder_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """World position of the right glenohumeral centre, mm (the rigs aim near the origin)."""
    yaw_deg: float = 0.0
    """Turn of the whole body about the world's vertical (+Z) through the shoulder, degrees;
    0 faces +Y (toward the cameras), positive turns counter-clockwise seen from above."""


@dataclass(config=STRICT_FINITE)
class SceneConfig:
    """A synthetic scene: cameras, body, placement, motion and image settings."""

    name: str = "scene"
    """Short name of the scene (used in logs and the default output folder)."""
    description: str = ""
    """Free text: what the scene is for."""
    rig: str = DEFAULT_RIG
    """Rig config (YAML, ``configs/rigs/*.yaml``); relative to the scene file, else the repo."""
    body: str | ArmBody = DEFAULT_BODY
    """Body config file (``configs/body/*.yaml``), or the body's fields inline."""
    placement: Placement | None = None
    """Simple placement (shoulder position + yaw); default when neither this nor T_world_thorax is given."""
    T_world_thorax: list[list[float]] | None = None
    """Explicit 4×4 thorax → world transform (mm, rigid); instead of ``placement``."""
    motion: MotionConfig = Field(default_factory=MotionConfig)
    """Keyframes (shoulder + elbow) and easing."""
    n_frames: Annotated[int, Field(ge=1)] = 30
    """Number of frames to render (frames 0 … n_frames − 1)."""
    fps: Annotated[float, Field(gt=0.0)] = 30.0
    """Frames per second (keyframes may be given in seconds)."""
    noise_sigma: NonNeg = 1.0
    """Gaussian sensor noise, standard deviation in 8-bit grey levels."""
    blur_sigma: NonNeg = 0.5
    """Gaussian optical blur, pixels (0: none)."""
    png_compression: Annotated[int, Field(ge=0, le=9)] = 3
    """PNG compression level of the written images, 0–9 (9: smallest, slowest)."""
    seed: int = 0
    """Seed of the sensor noise (each frame and camera derive their own)."""
    background: BackgroundConfig = Field(default_factory=BackgroundConfig)
    """Textured back wall and floor (see :class:`armtrack.tracker.synthetic.render.BackgroundConfig`)."""

    @model_validator(mode="after")
    def _consistent(self) -> SceneConfig:
        if self.placement is not None and self.T_world_thorax is not None:
            raise ValueError("give either 'placement' or 'T_world_thorax', not both")
        if self.T_world_thorax is not None:
            T = np.asarray(self.T_world_thorax, dtype=np.float64)
            if T.shape != (4, 4):
                raise ValueError(f"'T_world_thorax' must be a 4×4 matrix, got shape {T.shape}")
            R = T[:3, :3]
            if (
                not np.isfinite(T).all()
                or np.abs(R.T @ R - np.eye(3)).max() > 1e-6
                or np.linalg.det(R) < 0
                or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9
            ):
                raise ValueError(
                    "'T_world_thorax' must be rigid: an orthonormal rotation (det +1), last row 0 0 0 1"
                )
        t = [k.frame_index(self.fps) for k in self.motion.keyframes]
        for i in range(1, len(t)):
            if not t[i] > t[i - 1]:
                raise ValueError(
                    f"motion.keyframes[{i}] is at frame {t[i]:g}, not after keyframes[{i - 1}] at "
                    f"{t[i - 1]:g}; keyframes must be in strictly increasing order"
                )
        return self


def placement_to_T_world_thorax(placement: Placement, body: ArmBody) -> np.ndarray:
    """``T_world_thorax`` (4, 4) mm putting the body's shoulder at ``placement.shoulder_mm``."""
    y = math.radians(placement.yaw_deg)
    Rz = np.array(
        [[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]]
    )
    T = np.eye(4)
    T[:3, :3] = Rz @ R_WORLD_THORAX_0
    T[:3, 3] = np.asarray(placement.shoulder_mm) - T[:3, :3] @ np.asarray(body.shoulder_offset_mm)
    return T


def _resolve(path: str, field: str, source: Path | None) -> Path:
    where = source if source is not None else "scene"
    bases = [source.parent] if source is not None else []
    return resolve_path(path, f"{where}: {field}", bases)


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A resolved scene: its config plus the rig, body and thorax placement it names.

    Attributes:
        config: the validated :class:`SceneConfig`.
        source: the scene file (``None`` when built from a mapping).
        rig: the cameras.
        rig_path: the rig file the cameras came from.
        body: the body sizes.
        T_world_thorax: (4, 4) float64, thorax → world, mm.
    """

    config: SceneConfig
    source: Path | None
    rig: Rig
    rig_path: Path
    body: ArmBody
    T_world_thorax: np.ndarray

    @property
    def frames(self) -> range:
        """All frame indices of the scene."""
        return range(self.config.n_frames)

    def motion(self, frames: Sequence[int] | None = None) -> MotionSamples:
        """The keyframed motion sampled at ``frames`` (default: all)."""
        return sample_motion(
            self.config.motion, list(self.frames if frames is None else frames), self.config.fps
        )

    def pose(self, frames: Sequence[int] | int | None = None) -> ArmPose:
        """Batched float64 :class:`ArmPose` ``(F, …)`` at ``frames`` (an int gives ``F = 1``)."""
        fr = [frames] if isinstance(frames, int) else frames
        m = self.motion(fr)
        T = torch.as_tensor(self.T_world_thorax, dtype=torch.float64)
        return forward_kinematics(m.shoulder_q, torch.deg2rad(m.elbow_flexion_deg), self.body, T)

    def render_frame(self, frame: int, *, cameras: Sequence[str] | None = None) -> dict[str, View]:
        """Render one frame from every camera (or ``cameras``)."""
        prims = body_primitives(self.pose(frame)[0], self.body)
        c = self.config
        return render_views(
            prims,
            self.rig,
            background=c.background,
            noise_sigma=c.noise_sigma,
            blur_sigma=c.blur_sigma,
            seed=(c.seed * 1_000_003 + frame) & 0xFFFFFFFF,
            cameras=cameras,
        )

    def truth(self, frames: Sequence[int] | None = None) -> list[dict[str, Any]]:
        """Ground truth per frame, JSON-friendly (the records of ``truth.json``).

        Quaternion signs are continuous along the whole sequence (from frame 0), whichever
        ``frames`` are asked for.
        """
        fr = list(self.frames if frames is None else frames)
        if not fr:
            return []
        # Sampled from frame 0 on, so quaternion signs agree however the frames are split.
        m_all = self.motion(range(max(fr) + 1))
        m = MotionSamples(m_all.frames[fr], m_all.shoulder_q[fr], m_all.elbow_flexion_deg[fr])
        pose = self.pose(fr)
        elev, plane, twist = quaternion_to_swing_twist(m.shoulder_q)
        out = []
        for i, f in enumerate(fr):
            out.append(
                {
                    "frame": int(f),
                    "time_s": f / self.config.fps,
                    "shoulder_quaternion_wxyz": m.shoulder_q[i].tolist(),
                    "elbow_flexion_deg": float(m.elbow_flexion_deg[i]),
                    "swing_twist_deg": {
                        "elevation": float(elev[i]),
                        "plane": float(plane[i]),
                        "twist": float(twist[i]),
                    },
                    "shoulder_mm": pose.shoulder_mm[i].tolist(),
                    "elbow_mm": pose.elbow_mm[i].tolist(),
                    "wrist_mm": pose.wrist_mm[i].tolist(),
                    "hand_mm": pose.hand_mm[i].tolist(),
                    "T_world_thorax": self.T_world_thorax.tolist(),
                }
            )
        return out

    def resolved_dict(self) -> dict[str, Any]:
        """The config as saved with a render: body inline, rig path portable, explicit pose."""
        d = config_to_dict(self.config)
        d["rig"] = portable(self.rig_path)
        d["body"] = config_to_dict(self.body)
        for k in d["motion"]["keyframes"]:
            for key in [key for key, v in k.items() if v is None]:
                del k[key]
            if "quaternion" in k:
                k.pop("twist_deg", None)
        for key in ("placement", "T_world_thorax"):
            if d[key] is None:
                del d[key]
        return d

    def fingerprint(self) -> str:
        """SHA-256 of everything that decides the rendered pixels (not names, paths or PNG level).

        Two scenes with the same fingerprint render the same images; a scene folder records it
        in ``truth.json`` so a re-run can tell whether the frames on disk are still valid.
        """
        d = self.resolved_dict()
        for k in ("name", "description", "png_compression", "rig", "placement"):
            d.pop(k, None)
        if not self.config.background.enabled:
            d["background"] = {"enabled": False}
        d["T_world_thorax"] = np.round(self.T_world_thorax, 9).tolist()
        d["cameras"] = [
            [
                c.name,
                c.width,
                c.height,
                np.round(c.K, 9).tolist(),
                np.round(c.dist, 12).tolist(),
                np.round(c.T_world_cam, 6).tolist(),
            ]
            for c in self.rig.cameras
        ]
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def _build(cfg: SceneConfig, source: Path | None, *, strict: bool = False) -> Scene:
    where = str(source) if source is not None else "scene"
    rig_path = _resolve(cfg.rig, "rig", source)
    try:
        rig = load_rig(rig_path)
    except ConfigError as err:
        raise ConfigError(f"{where}: rig: {err}") from None
    if isinstance(cfg.body, str):
        body_path = _resolve(cfg.body, "body", source)
        try:
            body = load_body(body_path)
        except ConfigError as err:
            raise ConfigError(f"{where}: body: {err}") from None
    else:
        body = cfg.body
    if cfg.T_world_thorax is not None:
        T = np.asarray(cfg.T_world_thorax, dtype=np.float64)
    else:
        T = placement_to_T_world_thorax(cfg.placement or Placement(), body)
    scene = Scene(
        config=cfg, source=source, rig=rig, rig_path=rig_path, body=body, T_world_thorax=T
    )
    _check_cameras(scene, where, strict=strict)
    return scene


def _check_keyframes(cfg: SceneConfig, where: str, *, strict: bool) -> None:
    """Refuse (``strict``) or log a keyframe after the scene's last frame.

    Scenes cut short on purpose (``n_frames`` overridden for a quick run, and the resolved
    ``scene.yaml`` of such a render) leave their later keyframes out: that is not an error.
    """
    last = cfg.n_frames - 1
    for i, k in enumerate(cfg.motion.keyframes):
        if k.frame_index(cfg.fps) > last:
            key, value = ("frame", k.frame) if k.frame is not None else ("time_s", k.time_s)
            msg = (
                f"{where}: motion.keyframes[{i}].{key} = {value:g} is after the scene's last "
                f"frame {last} (n_frames: {cfg.n_frames}); move it to frame {last} or earlier, "
                "or raise n_frames"
            )
            if strict:
                raise ConfigError(msg)
            log.info("%s (the motion is cut there)", msg)
            return


def _check_cameras(scene: Scene, where: str, *, strict: bool) -> None:
    """Refuse (``strict``) or warn about a camera with the subject (its shoulder at frame 0)
    behind it: it renders an empty image."""
    shoulder = scene.pose(0).shoulder_mm[0].numpy()
    for cam in scene.rig.cameras:
        z = float((cam.T_cam_world @ np.append(shoulder, 1.0))[2])
        if not z > 0:
            x, y, zw = shoulder
            msg = (
                f"{where}: rig {portable(scene.rig_path)}: camera {cam.name!r} faces away from the "
                f"subject (its shoulder at ({x:.0f}, {y:.0f}, {zw:.0f}) mm is {-z:.0f} mm behind "
                "it); aim the camera's target_mm at the subject, or move the subject (placement)"
            )
            if strict:
                raise ConfigError(msg)
            log.warning("%s", msg)


def load_scene(path: str | Path, overrides: Sequence[str] = (), *, strict: bool = False) -> Scene:
    """Load and resolve a scene file.

    Args:
        path: the scene YAML.
        overrides: dotted ``key=value`` overrides, e.g. ``("seed=3", "n_frames=2")``.
        strict: for a scene file given by a user: refuse a camera facing away from the subject,
            and a keyframe after the last frame unless ``overrides`` set ``n_frames`` (a scene
            cut short on purpose); otherwise (a scene folder's own file) they are logged.

    Raises:
        ConfigError: missing file, invalid YAML, unknown keys, impossible values, or a rig/body
            file that cannot be found or read; the message names the file and the field.
    """
    p = Path(path)
    cfg = load_config(SceneConfig, p, overrides)
    cut_short = any(o.split("=", 1)[0].strip() == "n_frames" for o in overrides)
    _check_keyframes(cfg, str(p), strict=strict and not cut_short)
    return _build(cfg, p.resolve(), strict=strict)


def scene_from_mapping(
    data: Mapping[str, Any], overrides: Sequence[str] = (), *, source: Path | None = None
) -> Scene:
    """Build a scene from an in-memory mapping (relative paths: ``source``'s folder, then the repo)."""
    cfg = load_config(SceneConfig, apply_overrides(dict(data), overrides))
    _check_keyframes(cfg, str(source) if source is not None else "scene", strict=False)
    return _build(cfg, source)


def save_scene(scene: Scene, path: str | Path) -> None:
    """Write the resolved scene (:meth:`Scene.resolved_dict`) as YAML, atomically; it loads back."""
    import yaml

    with atomic_write(path) as f:
        f.write(
            "# Resolved by `armtrack render`: this file renders the same images again.\n"
            "# Fields: tracker/scene.py (SceneConfig); format: sample_scenes/README.md.\n"
        )
        yaml.safe_dump(
            scene.resolved_dict(), f, sort_keys=False, default_flow_style=None, allow_unicode=True
        )


@dataclasses.dataclass(frozen=True)
class RenderResult:
    """What :func:`render_scene` did: frames rendered and skipped, and frames left from a
    previous scene (``stale``, only with ``overwrite``)."""

    rendered: tuple[int, ...]
    skipped: tuple[int, ...]
    stale: tuple[int, ...]


def render_scene(
    scene: Scene,
    out_dir: str | Path,
    frames: Sequence[int] | None = None,
    *,
    overwrite: bool = False,
    depth: bool = True,
    keep_scene_file: Path | None = None,
    on_frame: Any = None,
) -> RenderResult:
    """Render ``scene`` into a scene folder (:mod:`armtrack.tracker.synthetic.scene_dir`), resuming where it stopped.

    Writes the resolved ``scene.yaml`` (unless ``keep_scene_file`` is that folder's own scene
    file), ``calibration.yaml``, one image (+ depth, labels) per camera and frame, and
    ``truth.json`` (merged with the frames already there). Frames whose files are all present are
    skipped unless ``overwrite``; ``truth.json`` is started before the first frame, so an
    interrupted render resumes without ``overwrite``.

    Args:
        scene: the scene (:func:`load_scene`).
        out_dir: the scene folder (created).
        frames: frames to render (default: all of the scene's).
        overwrite: re-render frames already there, and accept a folder of another scene.
        depth: write depth PNGs.
        keep_scene_file: the scene file the scene came from, kept as written (with comments) when
            it is the folder's own ``scene.yaml``.
        on_frame: ``on_frame(frame)`` after each rendered frame (progress bars).

    Raises:
        ValueError: the folder holds frames of a different scene and ``overwrite`` is false.
    """
    from armtrack.tracker.sensing.cameras import write_calibration
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    sd = SceneDir(out_dir)
    frame_range = list(scene.frames if frames is None else frames)
    outside = [f for f in frame_range if not 0 <= f < scene.config.n_frames]
    if outside:
        raise ValueError(
            f"frames {outside[:5]} are outside the scene, which has frames 0…"
            f"{scene.config.n_frames - 1}; ask for frames in that range"
        )
    fingerprint = scene.fingerprint()
    same = sd.truth_fingerprint() == fingerprint
    stale: list[int] = []
    if sd.has_frames() and not same:
        if not overwrite:
            raise ValueError(
                f"{sd.root} holds frames of a different scene (or of an unfinished render of one); "
                "pass --overwrite to re-render, or choose another output folder"
            )
        if sd.calibration_yaml.is_file():
            stale = sorted(set(sd.frames(scene.rig.names[0])) - set(frame_range))
    cams = scene.rig.names
    todo = [f for f in frame_range if overwrite or not sd.is_frame_done(f, cams, depth=depth)]
    # everything that can fail on the scene's values fails here, before anything is written
    pose = scene.pose(frame_range) if frame_range else None
    if pose is not None and not all(
        torch.isfinite(t).all() for t in (pose.elbow_mm, pose.wrist_mm, pose.hand_mm)
    ):
        raise ValueError(f"{scene.config.name}: the motion gives non-finite joint positions")
    first = scene.render_frame(todo[0]) if todo else None
    own = (
        keep_scene_file is not None
        and sd.scene_yaml.is_file()
        and sd.scene_yaml.resolve() == Path(keep_scene_file).resolve()
    )
    if not own:
        save_scene(scene, sd.scene_yaml)
    write_calibration(scene.rig, sd.calibration_yaml)
    cfg = scene.config
    if not same:  # start this scene's truth (so an interrupted run resumes without overwrite)
        sd.write_truth([], fps=cfg.fps, merge=False, scene_fingerprint=fingerprint)
    for f in todo:
        views = first if f == todo[0] and first is not None else scene.render_frame(f)
        sd.write_frame(f, views, depth=depth, png_compression=cfg.png_compression)
        if on_frame is not None:
            on_frame(f)
    sd.write_truth(scene.truth(frame_range), fps=cfg.fps, merge=True, scene_fingerprint=fingerprint)
    done = set(todo)
    return RenderResult(
        rendered=tuple(todo),
        skipped=tuple(f for f in frame_range if f not in done),
        stale=tuple(stale),
    )
