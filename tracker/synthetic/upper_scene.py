"""Upper-body scenes: a YAML file with ``kind: upper_body``, and its render into a scene folder.

The body (:mod:`armtrack.tracker.synthetic.upper_body`) is drawn as the blended surface of
:mod:`armtrack.tracker.synthetic.soft_body`, meshed per frame, so the tracker's primitives only
approximate it. The fields are :class:`UpperSceneConfig`'s, loaded strictly (unknown keys, NaN and
impossible values are a :class:`armtrack.config.ConfigError` naming the file and the field). Paths
(``rig``, ``body``) are tried relative to the scene file's folder first, then to the repository.

World frame (that of :mod:`armtrack.tracker.sensing.cameras`): mm, Z up, the subject faces +Y,
its right is +X. A thorax keyframe gives the world position of the thorax origin (IJ), a turn
``yaw_deg`` about the world vertical (0 faces +Y), a forward ``lean_deg`` and a ``side_lean_deg``
(to the right): ``R_world_thorax = Rz(yaw) · R0 · Rz(−lean) · Rx(side)``, ``R0`` the upright
thorax (X forward = world +Y, Y up = +Z, Z right = +X). Arm keyframes are those of
:mod:`armtrack.tracker.synthetic.motion` (swing–twist or quaternion, elbow flexion) plus
``pronation_deg``; the left arm's are in the right-arm convention (mirrored as
:mod:`armtrack.limits.frames` mirrors left arms). Everything is interpolated with the same eased
parameter per segment; frames outside the keyframes hold the nearest one.

The render writes today's scene-folder layout (:mod:`armtrack.tracker.synthetic.scene_dir`) into
a partial folder renamed into place at the end, so a failed render leaves nothing. ``truth.json``
keeps the single-arm fields for the right arm and adds ``pronation_deg``, ``left_arm`` per frame
and the body sizes (``body``) at the top.

Example:
    >>> scene = upper_scene_from_mapping({"kind": "upper_body", "n_frames": 2, "rig": "configs/rigs/tiny.yaml"})
    >>> scene.pose([0, 1]).n_frames, scene.config.background.enabled
    (2, True)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
import yaml
from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass

from armtrack.config import STRICT_FINITE, ConfigError, apply_overrides, config_to_dict, load_config
from armtrack.fileio import atomic_write
from armtrack.resources import portable, resolve_path
from armtrack.tracker.sensing.cameras import Rig, load_rig
from armtrack.tracker.synthetic.motion import quaternion_to_swing_twist
from armtrack.tracker.synthetic.render import BackgroundConfig, Light, MeshPart, View, render_views
from armtrack.tracker.synthetic.scene import RenderResult
from armtrack.tracker.synthetic.soft_body import PART_NAMES, SoftBodyConfig, body_mesh
from armtrack.tracker.synthetic.upper_body import (
    ARM_SIDES,
    ArmMotion,
    ThoraxMotion,
    UpperBodyPose,
    UpperBodySizes,
    forward_kinematics,
    load_upper_body,
    sample_arm,
    thorax_transforms,
)

__all__ = [
    "SCENE_KIND",
    "LightingConfig",
    "UpperScene",
    "UpperSceneConfig",
    "is_upper_scene_file",
    "load_upper_scene",
    "render_upper_scene",
    "save_upper_scene",
    "upper_scene_from_mapping",
]

log = logging.getLogger(__name__)

SCENE_KIND = "upper_body"
DEFAULT_RIG = "configs/rigs/default.yaml"
NonNeg = Annotated[float, Field(ge=0.0)]


@dataclass(config=STRICT_FINITE)
class LightingConfig:
    """A directional light that wanders smoothly over the sequence (seeded), plus ambient light."""

    direction: tuple[float, float, float] = (0.3, 0.6, 0.75)
    """Mean world direction toward the light (normalised on use)."""
    ambient: Annotated[float, Field(ge=0.0, le=1.5)] = 0.45
    """Mean ambient weight."""
    diffuse: Annotated[float, Field(ge=0.0, le=1.5)] = 0.55
    """Mean diffuse weight."""
    direction_jitter_deg: Annotated[float, Field(ge=0.0, le=60.0)] = 20.0
    """Amplitude of the light direction's wander, degrees (0: fixed)."""
    intensity_jitter: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.15
    """Relative amplitude of the brightness change (0: fixed)."""
    period_frames: Annotated[float, Field(gt=0.0)] = 40.0
    """Time scale of the variation, frames."""
    seed: int = 0
    """Seed of the variation's phases."""

    @model_validator(mode="after")
    def _dir(self) -> LightingConfig:
        if not math.hypot(*self.direction) > 1e-6:
            raise ValueError("'direction' must be a non-zero vector")
        return self

    def light(self, frame: int) -> Light:
        """The light of ``frame``."""
        rng = np.random.default_rng([int(self.seed) & 0xFFFFFFFF, 0x11])
        ph = rng.uniform(0, 2 * np.pi, size=3)
        t = 2 * np.pi * frame / self.period_frames
        d = np.asarray(self.direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        j = math.radians(self.direction_jitter_deg)
        az, el = j * math.sin(t + ph[0]), 0.5 * j * math.sin(0.61 * t + ph[1])
        ca, sa = math.cos(az), math.sin(az)
        d = np.array([ca * d[0] - sa * d[1], sa * d[0] + ca * d[1], d[2]])
        side = np.cross(d, [0.0, 0.0, 1.0])
        side = side / max(np.linalg.norm(side), 1e-9)
        d = math.cos(el) * d + math.sin(el) * np.cross(side, d)
        s = 1.0 + self.intensity_jitter * math.sin(0.77 * t + ph[2])
        return Light(
            tuple(float(x) for x in d / np.linalg.norm(d)), self.ambient * s, self.diffuse * s
        )


@dataclass(config=STRICT_FINITE)
class UpperSceneConfig:
    """A synthetic upper-body scene: cameras, body, surface, motions, lighting and image settings."""

    kind: Literal["upper_body"]
    """Must be ``upper_body`` (what tells this file from a single-arm scene)."""
    name: str = "upper_scene"
    """Short name of the scene (logs, default output folder)."""
    description: str = ""
    """Free text: what the scene is for."""
    rig: str = DEFAULT_RIG
    """Rig config (YAML); relative to the scene file, else the repository."""
    body: str | UpperBodySizes = Field(default_factory=UpperBodySizes)
    """Body sizes inline, or a YAML file of :class:`UpperBodySizes` fields."""
    surface: SoftBodyConfig = Field(default_factory=SoftBodyConfig)
    """How the blended surface is built and meshed."""
    thorax: ThoraxMotion = Field(default_factory=ThoraxMotion)
    """Keyframed trunk motion."""
    right_arm: ArmMotion = Field(default_factory=ArmMotion)
    """Keyframed right arm."""
    left_arm: ArmMotion = Field(default_factory=ArmMotion)
    """Keyframed left arm (right-arm convention, mirrored)."""
    n_frames: Annotated[int, Field(ge=1)] = 30
    """Number of frames (0 … n_frames − 1)."""
    fps: Annotated[float, Field(gt=0.0)] = 30.0
    """Frames per second (for keyframes given in seconds)."""
    noise_sigma: NonNeg = 1.0
    """Gaussian sensor noise, 8-bit grey levels."""
    blur_sigma: NonNeg = 0.5
    """Gaussian optical blur, pixels."""
    png_compression: Annotated[int, Field(ge=0, le=9)] = 3
    """PNG compression level 0–9."""
    seed: int = 0
    """Seed of the sensor noise (each frame and camera derive their own)."""
    background: BackgroundConfig = Field(default_factory=BackgroundConfig)
    """Textured back wall and floor (on by default)."""
    lighting: LightingConfig = Field(default_factory=LightingConfig)
    """The light, varying per frame."""

    @model_validator(mode="after")
    def _ordered(self) -> UpperSceneConfig:
        for field in ("thorax", "right_arm", "left_arm"):
            keys = getattr(self, field).keyframes
            if not keys:
                raise ValueError(f"'{field}.keyframes' needs at least one keyframe")
            t = [k.frame_index(self.fps) for k in keys]
            for i in range(1, len(t)):
                if not t[i] > t[i - 1]:
                    raise ValueError(
                        f"{field}.keyframes[{i}] is at frame {t[i]:g}, not after keyframes[{i - 1}] "
                        f"at {t[i - 1]:g}; keyframes must be in strictly increasing order"
                    )
        return self


@dataclasses.dataclass(frozen=True, eq=False)
class UpperScene:
    """A resolved upper-body scene: its config plus the rig and body sizes it names."""

    config: UpperSceneConfig
    source: Path | None
    rig: Rig
    rig_path: Path
    body: UpperBodySizes

    @property
    def frames(self) -> range:
        """All frame indices of the scene."""
        return range(self.config.n_frames)

    def pose(self, frames: Sequence[int] | None = None) -> UpperBodyPose:
        """The pose at ``frames`` (default: all); quaternion signs continuous from frame 0."""
        fr = list(self.frames if frames is None else frames)
        c = self.config
        span = list(range(max(fr) + 1)) if fr else []
        arms = {s: sample_arm(getattr(c, f"{s}_arm"), span, c.fps) for s in ARM_SIDES}
        return UpperBodyPose(
            thorax_transforms(c.thorax, fr, c.fps),
            {s: a[0][fr] for s, a in arms.items()},
            {s: a[1][fr] for s, a in arms.items()},
            {s: a[2][fr] for s, a in arms.items()},
        )

    def mesh_parts(self, frame: int) -> list[MeshPart]:
        """The blended surface of ``frame`` as one :class:`MeshPart` per part id."""
        mesh = body_mesh(self.pose([frame]), self.body, self.config.surface)
        parts = []
        for pid in np.unique(mesh.part_ids):
            tri = mesh.triangles[mesh.part_ids == pid]
            used, inv = np.unique(tri, return_inverse=True)
            parts.append(
                MeshPart(
                    PART_NAMES[int(pid)],
                    int(pid),
                    mesh.vertices[used],
                    inv.reshape(-1, 3),
                    mesh.T_world_part[int(pid)],
                    texture_seed=self.body.texture_seed + int(pid),
                )
            )
        return parts

    def render_frame(self, frame: int, *, cameras: Sequence[str] | None = None) -> dict[str, View]:
        """Render one frame from every camera (or ``cameras``)."""
        c = self.config
        return render_views(
            self.mesh_parts(frame),
            self.rig,
            background=c.background,
            noise_sigma=c.noise_sigma,
            blur_sigma=c.blur_sigma,
            seed=(c.seed * 1_000_003 + frame) & 0xFFFFFFFF,
            cameras=cameras,
            light=c.lighting.light(frame),
        )

    def truth(self, frames: Sequence[int] | None = None) -> list[dict[str, Any]]:
        """Ground truth per frame, JSON-friendly (the records of ``truth.json``)."""
        fr = list(self.frames if frames is None else frames)
        if not fr:
            return []
        pose = self.pose(fr)
        j = forward_kinematics(pose, self.body)
        out = []
        for i, f in enumerate(fr):
            arms = {}
            for side in ARM_SIDES:
                q = pose.shoulder_q[side][i]
                e, p, t = (float(x) for x in quaternion_to_swing_twist(torch.as_tensor(q)))
                a = j.arm(side)
                arms[side] = {
                    "shoulder_quaternion_wxyz": q.tolist(),
                    "elbow_flexion_deg": float(pose.elbow_flexion_deg[side][i]),
                    "pronation_deg": float(pose.pronation_deg[side][i]),
                    "swing_twist_deg": {"elevation": e, "plane": p, "twist": t},
                    "shoulder_mm": a.shoulder_mm[i].tolist(),
                    "elbow_mm": a.elbow_mm[i].tolist(),
                    "wrist_mm": a.wrist_mm[i].tolist(),
                    "hand_mm": a.hand_mm[i].tolist(),
                }
            light = self.config.lighting.light(f)
            out.append(
                {
                    "frame": int(f),
                    "time_s": f / self.config.fps,
                    **arms["right"],
                    "T_world_thorax": pose.T_world_thorax[i].tolist(),
                    "left_arm": arms["left"],
                    "light": {
                        "direction": list(light.direction),
                        "ambient": light.ambient,
                        "diffuse": light.diffuse,
                    },
                }
            )
        return out

    def resolved_dict(self) -> dict[str, Any]:
        """The config as saved with a render: body inline, rig path portable."""
        d = config_to_dict(self.config)
        d["rig"] = portable(self.rig_path)
        d["body"] = config_to_dict(self.body)
        for motion in ("thorax", "right_arm", "left_arm"):
            for k in d[motion]["keyframes"]:
                for key in [key for key, v in k.items() if v is None]:
                    del k[key]
                if "quaternion" in k:
                    k.pop("twist_deg", None)
        return d

    def fingerprint(self) -> str:
        """SHA-256 of everything that decides the rendered pixels (not names, paths or PNG level)."""
        d = self.resolved_dict()
        for k in ("name", "description", "png_compression", "rig"):
            d.pop(k, None)
        d["cameras"] = [
            [c.name, c.width, c.height, np.round(c.K, 9).tolist(), np.round(c.dist, 12).tolist(),
             np.round(c.T_world_cam, 6).tolist()]
            for c in self.rig.cameras
        ]  # fmt: skip
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def is_upper_scene_file(path: str | Path) -> bool:
    """Whether the YAML file at ``path`` says ``kind: upper_body`` (unreadable files: ``False``,
    so the single-arm loader reports the problem)."""
    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return False
    return isinstance(data, dict) and data.get("kind") == SCENE_KIND


def _build(cfg: UpperSceneConfig, source: Path | None, *, strict: bool) -> UpperScene:
    where = str(source) if source is not None else "scene"
    bases = [source.parent] if source is not None else []
    rig_path = resolve_path(cfg.rig, f"{where}: rig", bases)
    try:
        rig = load_rig(rig_path)
    except ConfigError as err:
        raise ConfigError(f"{where}: rig: {err}") from None
    body = cfg.body
    if isinstance(body, str):
        try:
            body = load_upper_body(resolve_path(body, f"{where}: body", bases))
        except ConfigError as err:
            raise ConfigError(f"{where}: body: {err}") from None
    scene = UpperScene(cfg, source, rig, rig_path, body)
    ij = scene.pose([0]).T_world_thorax[0, :, 3]
    for cam in rig.cameras:
        z = float((cam.T_cam_world @ ij)[2])
        if not z > 0:
            msg = (
                f"{where}: rig {portable(rig_path)}: camera {cam.name!r} faces away from the body "
                f"(its thorax at frame 0 is {-z:.0f} mm behind it); aim the camera at the subject "
                "or move the thorax (thorax.keyframes[0].position_mm)"
            )
            if strict:
                raise ConfigError(msg)
            log.warning("%s", msg)
    return scene


def load_upper_scene(
    path: str | Path, overrides: Sequence[str] = (), *, strict: bool = False
) -> UpperScene:
    """Load and resolve an upper-body scene file.

    Raises:
        ConfigError: missing file, invalid YAML, unknown keys, impossible values, a rig or body
            that cannot be read, or (``strict``) a camera facing away from the body.
    """
    p = Path(path)
    cfg = load_config(UpperSceneConfig, p, overrides)
    return _build(cfg, p.resolve(), strict=strict)


def upper_scene_from_mapping(
    data: Mapping[str, Any], overrides: Sequence[str] = (), *, source: Path | None = None
) -> UpperScene:
    """Build an upper-body scene from an in-memory mapping (relative paths: ``source``'s folder, then the repo)."""
    cfg = load_config(UpperSceneConfig, apply_overrides(dict(data), overrides))
    return _build(cfg, source, strict=False)


def save_upper_scene(scene: UpperScene, path: str | Path) -> None:
    """Write the resolved scene as YAML, atomically; it loads back with :func:`load_upper_scene`."""
    with atomic_write(path) as f:
        f.write(
            "# Resolved by `armtrack render`: this file renders the same images again.\n"
            "# Fields: tracker/synthetic/upper_scene.py (UpperSceneConfig).\n"
        )
        yaml.safe_dump(
            scene.resolved_dict(), f, sort_keys=False, default_flow_style=None, allow_unicode=True
        )


def _truth_extra(scene: UpperScene) -> dict[str, Any]:
    from armtrack.tracker.synthetic.scene_dir import CONVENTIONS

    return {
        "kind": SCENE_KIND,
        "body": config_to_dict(scene.body),
        "conventions": {
            **CONVENTIONS,
            "labels_png": "uint8 part ids: 0 background, "
            + ", ".join(f"{k} {v}" for k, v in PART_NAMES.items()),
            "pronation_deg": "forearm pronation-supination; 0 neutral (palm toward the body), "
            "positive palm down; hand frame R_fore Rx(-p)",
            "left_arm": "the left arm in the right-arm convention: posed as a right arm, then "
            "mirrored across the thorax's sagittal plane (limits.frames.mirror_markers, thorax Z)",
            "right_arm": "the top-level shoulder/elbow/wrist/hand fields and pronation_deg",
        },
    }


def _check_out(out: Path, overwrite: bool) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder; choose another output folder")
    entries = {p.name for p in out.iterdir()}
    if not entries:
        return
    if not overwrite:
        raise ValueError(
            f"{out} is not empty; pass --overwrite to replace it, or choose another folder"
        )
    if not entries & {"scene.yaml", "truth.json", "images", "calibration.yaml"}:
        raise ValueError(
            f"{out} does not look like a scene folder (no scene.yaml, truth.json or images/); "
            "it is not replaced: choose another output folder"
        )


def render_upper_scene(
    scene: UpperScene,
    out_dir: str | Path,
    frames: Sequence[int] | None = None,
    *,
    overwrite: bool = False,
    depth: bool = True,
    keep_scene_file: Path | None = None,
    on_frame: Callable[[int], Any] | None = None,
) -> RenderResult:
    """Render ``scene`` into the scene folder ``out_dir``, all at once.

    Everything is written into a partial folder beside ``out_dir`` that replaces it at the end;
    on any failure the partial folder is removed and ``out_dir`` is left as it was. The folder's
    ``scene.yaml`` is the resolved scene, or ``keep_scene_file`` itself (comments kept) when that
    is the file inside ``out_dir`` the scene came from.

    Raises:
        ValueError: frames outside the scene, a non-empty ``out_dir`` without ``overwrite``, a
            non-finite pose, or a body surface that cannot be meshed.
    """
    from armtrack.tracker.sensing.cameras import write_calibration
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    out = Path(out_dir)
    fr = list(scene.frames if frames is None else frames)
    outside = [f for f in fr if not 0 <= f < scene.config.n_frames]
    if outside or not fr:
        raise ValueError(
            f"frames {outside[:5]} are outside the scene, which has frames 0…"
            f"{scene.config.n_frames - 1}; ask for frames in that range"
        )
    _check_out(out, overwrite)
    pose = scene.pose(fr)
    j = forward_kinematics(pose, scene.body)
    if not all(
        np.isfinite(a).all()
        for side in ARM_SIDES
        for a in (j.arm(side).elbow_mm, j.arm(side).wrist_mm, j.arm(side).hand_mm)
    ):
        raise ValueError(f"{scene.config.name}: the motion gives non-finite joint positions")
    first = scene.render_frame(fr[0])  # fails here on the scene's values, before any write
    own = keep_scene_file if keep_scene_file is not None and keep_scene_file.is_file() else None
    if own is not None and out.resolve() != own.resolve().parent:
        own = None
    original = own.read_bytes() if own is not None else None
    partial = out.parent / f".{out.name}.partial-{os.getpid()}"
    if partial.exists():
        shutil.rmtree(partial)
    try:
        sd = SceneDir(partial)
        partial.mkdir(parents=True)
        if original is not None:
            with atomic_write(sd.scene_yaml, "wb") as f:
                f.write(original)
        else:
            save_upper_scene(scene, sd.scene_yaml)
        write_calibration(scene.rig, sd.calibration_yaml)
        cfg = scene.config
        for f in fr:
            views = first if f == fr[0] else scene.render_frame(f)
            sd.write_frame(f, views, depth=depth, png_compression=cfg.png_compression)
            if on_frame is not None:
                on_frame(f)
        sd.write_truth(
            scene.truth(fr),
            fps=cfg.fps,
            merge=False,
            scene_fingerprint=scene.fingerprint(),
            extra=_truth_extra(scene),
        )
        if out.exists():
            shutil.rmtree(out)
        partial.rename(out)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return RenderResult(rendered=tuple(fr), skipped=(), stale=())
