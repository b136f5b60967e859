"""Tracking sessions of the service: one :class:`armtrack.tracker.fitting.sequence.SequenceTracker`
(``tracker: arm``) or :class:`armtrack.tracker.fitting.upper_track.UpperBodyTracker`
(``tracker: upper``) each, plus what stays fixed over the sequence (rig, sizes, config, model,
torso pose). An upper-body session's image frames go through stereo and background removal
(:func:`armtrack.tracker.sensing.segment.remove_background`); its point frames are taken as the
body's points. Its sizes are given at creation or the anthropometric prior's mean: the
calibration stage of ``armtrack track`` needs frames ahead, which a live session does not have.

Frames of a session are fitted one at a time, in increasing ``frame`` order, and a failed fit
leaves the session as it was (see :mod:`armtrack.tracker.service`).
"""

from __future__ import annotations

import asyncio
import logging
import math
import secrets
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from armtrack.config import ConfigError, config_to_dict, load_config
from armtrack.errors import InputError
from armtrack.fileio import json_safe
from armtrack.tracker.fitting.body import ArmBody, load_body
from armtrack.tracker.fitting.sequence import TrackConfig
from armtrack.tracker.sensing.cameras import CalibrationError, Rig, read_calibration
from armtrack.tracker.service.budget import FitBudget
from armtrack.tracker.service.parse import ServiceError, as_transform, decode_image
from armtrack.tracker.service.schemas import SessionCreate
from armtrack.tracker.service.store import RETRY_BACKOFF_S, SessionStore
from armtrack.tracker.stages import check_limits_model, make_tracker

__all__ = [
    "RETRY_BACKOFF_S",
    "Session",
    "SessionStore",
    "build_session",
    "check_next_frame",
    "read_calibration_text",
    "rig_from_request",
    "session_model",
]

log = logging.getLogger(__name__)


def read_calibration_text(text: str) -> Rig:
    """A :class:`armtrack.tracker.sensing.cameras.Rig` from the text of an OpenCV FileStorage calibration file.

    Raises:
        ServiceError: 422 with :func:`armtrack.tracker.sensing.cameras.read_calibration`'s message (naming the
            key) when the text is not a usable calibration.
    """
    if not text.strip():
        raise ServiceError(422, "calibration: empty text; send the content of calibration.yaml")
    with tempfile.TemporaryDirectory(prefix="armtrack-calib-") as d:
        path = Path(d) / "calibration.yaml"
        path.write_text(text if text.endswith("\n") else text + "\n", encoding="utf-8")
        try:
            return read_calibration(path)
        except CalibrationError as err:
            raise ServiceError(422, str(err).replace(str(path), "calibration")) from None


def check_next_frame(last_frame: int | None, frame: int | None) -> int:
    """Check a client's frame number against a session's last: required (requests posted at the
    same time arrive in any order, so the service cannot number them) and after the last.

    Raises:
        ServiceError: 422 without a number, 409 when it does not follow the last frame.
    """
    if frame is None:
        nxt = 0 if last_frame is None else last_frame + 1
        raise ServiceError(
            422,
            f"frame: required; give each frame its number (the next one here is {nxt}, "
            "frames in increasing order)",
        )
    if last_frame is not None and frame <= last_frame:
        raise ServiceError(
            409,
            f"frame {frame}: the session is already at frame {last_frame}; frames must "
            "come in increasing order",
        )
    return int(frame)


@dataclass(eq=False)
class Session:
    """One tracking sequence (see the module docstring).

    Attributes:
        id: the session id (URL-safe).
        tracker: the warm-started per-frame fitter (``SequenceTracker`` for ``kind`` arm,
            ``UpperBodyTracker`` for upper).
        cfg: the resolved tracking configuration (``TrackConfig`` / ``UpperRunConfig``).
        rig: the calibrated cameras (``None``: point-cloud frames only).
        cameras: camera names an image frame-set must carry (those of the rig's stereo pairs).
        T_world_thorax: ``(4, 4)`` default torso pose, thorax → world, mm (arm only).
        limits_name: the joint-limit model's name (``None``: tracked without it).
    """

    id: str
    tracker: Any
    cfg: Any
    rig: Rig | None
    cameras: tuple[str, ...]
    T_world_thorax: np.ndarray
    limits_name: str | None
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    frames: int = 0
    last_frame: int | None = None
    last_pose: dict[str, Any] | None = None
    busy: bool = False
    created_s: float = field(default_factory=time.time)
    kind: str = "arm"
    """``arm`` (a :class:`SequenceTracker`, ``cfg`` a TrackConfig) or ``upper`` (an
    :class:`~armtrack.tracker.fitting.upper_track.UpperBodyTracker`, ``cfg`` an UpperRunConfig)."""

    @property
    def rig_cameras(self) -> int:
        """Cameras of the session's calibration (0 without one)."""
        return len(self.rig.names) if self.rig is not None else 0

    @property
    def config(self) -> dict[str, Any]:
        """The resolved configuration as a dict (the answer of ``POST /v1/sessions``)."""
        return config_to_dict(self.cfg)

    def close(self) -> None:
        """Nothing to release: the tracker lives in the server's process."""

    @property
    def prior(self) -> str:
        """The resolved ``fit.prior`` (arm), or ``limits`` / ``none`` (upper)."""
        if self.kind == "upper":
            return "limits" if self.cfg.track.fit.use_limits else "none"
        return str(self.cfg.fit.prior)

    def next_frame(self, frame: int | None) -> int:
        """Check the client's frame number (:func:`check_next_frame`)."""
        return check_next_frame(self.last_frame, frame)

    def decode_images(self, files: Mapping[str, bytes]) -> dict[str, np.ndarray]:
        """Check the camera names and decode one PNG/JPEG per camera into RGB images.

        Raises:
            ServiceError: 422 without a calibration, for unknown or missing cameras, an
                undecodable file or an image whose size differs from the calibration's.
        """
        if self.rig is None:
            raise ServiceError(
                422,
                "images: this session was created without a calibration; create one with "
                "'calibration' to send images, or send a point cloud {'points': ...}",
            )
        unknown = sorted(set(files) - set(self.rig.names))
        if unknown:
            raise ServiceError(
                422,
                f"images: unknown camera names {unknown}; the session's cameras are "
                f"{list(self.cameras)}",
            )
        missing = [c for c in self.cameras if c not in files]
        if missing:
            raise ServiceError(
                422,
                f"images: got {len(files)} image(s) {sorted(files)}, missing cameras {missing}; "
                f"send one image per camera of {list(self.cameras)}",
            )
        return {
            c: decode_image(files[c], f"images[{c!r}]", self.rig[c].image_size)
            for c in self.cameras
        }

    def fit_frame(
        self,
        frame: int,
        points_mm: np.ndarray | None,
        images: Mapping[str, bytes] | None,
        T_world_thorax: np.ndarray | None,
        budget: FitBudget | None = None,
    ) -> dict[str, Any] | None:
        """Decode + stereo (for images), then fit one frame; blocking (run it in a worker thread
        while holding :attr:`lock`).

        Args:
            frame: the frame index (from :meth:`next_frame`).
            points_mm: ``(N, 3)`` world points in mm, or ``None`` with ``images``.
            images: camera name → PNG/JPEG file bytes, or ``None`` with ``points_mm``.
            T_world_thorax: this frame's ``(4, 4)`` torso pose (``None``: the session's).
            budget: when given and abandoned before the fit commits, the session is left as
                it was and ``None`` returned.

        Returns:
            ``{"session", "frame", "pose" (FramePose dict, NaN → None), "cloud_points",
            "timings_s": {"decode", "stereo", "fit"}}``, or ``None`` (abandoned).

        Raises:
            ServiceError: 422 for bad images (see :meth:`decode_images`) or a stereo failure; 500
                when the fit raises — the tracker's state is then as before this frame.
        """
        timings = {"decode": 0.0, "stereo": 0.0, "fit": 0.0}
        if images is not None:
            t0 = time.perf_counter()
            decoded = self.decode_images(images)
            t1 = time.perf_counter()
            points_mm = self._stereo(decoded)
            timings["decode"], timings["stereo"] = t1 - t0, time.perf_counter() - t1
        if points_mm is None:
            raise ValueError("fit_frame: give points_mm (N, 3) or images, not neither")
        T = self.T_world_thorax if T_world_thorax is None else T_world_thorax
        saved = _snapshot(self.tracker)
        t0 = time.perf_counter()
        try:
            if self.kind == "upper":
                pose = self.tracker.step(frame, points_mm)
            else:
                pose = self.tracker.step(frame, points_mm, T)
        except Exception as err:  # any failure of the fit: keep the session as it was
            _restore(self.tracker, saved)
            log.exception("session %s frame %s: the fit raised", self.id, frame)
            at = "no frame yet" if self.last_frame is None else f"still at frame {self.last_frame}"
            raise ServiceError(
                500,
                f"frame {frame}: the fit raised {type(err).__name__}: {err}; the session is "
                f"unchanged ({at}) and accepts the next frame",
            ) from None
        timings["fit"] = time.perf_counter() - t0
        if budget is not None and not budget.commit():
            _restore(self.tracker, saved)
            log.info("session %s frame %s: past its time budget, dropped", self.id, frame)
            return None
        self.frames += 1
        self.last_frame = frame
        self.last_pose = json_safe(pose.to_dict())
        return {
            "session": self.id,
            "frame": frame,
            "pose": self.last_pose,
            "cloud_points": len(points_mm),
            "timings_s": timings,
        }

    def _stereo(self, images: Mapping[str, np.ndarray]) -> np.ndarray:
        from armtrack.tracker.sensing.pointcloud import frame_point_cloud
        from armtrack.tracker.sensing.stereo import StereoError

        assert self.rig is not None
        try:
            pts = np.asarray(frame_point_cloud(images, self.rig, self.cfg.stereo).points)
        except (StereoError, ValueError) as err:
            raise ServiceError(422, f"images: stereo failed: {err}") from None
        if self.kind == "upper":  # the whole body is fitted: the background must go first
            from armtrack.tracker.sensing.segment import remove_background

            pts = pts[remove_background(pts, self.rig, self.cfg.segment).kept]
        return pts

    def info(self) -> dict[str, Any]:
        """``GET /v1/sessions/{id}``: :func:`session_info`."""
        return session_info(self)


def session_info(session: Any) -> dict[str, Any]:
    """``GET /v1/sessions/{id}``'s answer for a session here or in a worker process: frames so
    far, the last pose, cameras, model, prior, tracker kind, whether a fit is running."""
    return {
        "id": session.id,
        "frames": session.frames,
        "last_frame": session.last_frame,
        "last_pose": session.last_pose,
        "cameras": list(session.cameras),
        "limits": session.limits_name,
        "prior": session.prior,
        "tracker": session.kind,
        "busy": session.busy,
    }


def _snapshot(tracker: Any) -> dict[str, Any]:
    """A copy of the tracker's state (tensors cloned), for :func:`_restore`."""
    return {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in vars(tracker).items()}


def _restore(tracker: Any, saved: Mapping[str, Any]) -> None:
    vars(tracker).clear()
    vars(tracker).update(saved)


def build_session(
    req: SessionCreate,
    fields_set: set[str],
    models: Mapping[str, Any],
    base_cfg: TrackConfig,
) -> Session:
    """Validate a ``POST /v1/sessions`` body and build the session (blocking: reads the
    calibration and rectifies the stereo pairs once, so a bad calibration fails here).

    Args:
        req: the validated body.
        fields_set: the keys present in the body (``limits`` left out → the default model).
        models: the loaded models by name, the default first.
        base_cfg: the server's TrackConfig; ``req.config`` overrides apply over it.

    Raises:
        ServiceError: 404 for an unknown model, 422 for a bad calibration, body, torso pose,
            initial pose or config override (the message is the config's, naming the key).
    """
    if req.tracker == "upper":
        raise ServiceError(
            422, "tracker: upper sessions are built by service.upper_sessions.build_upper_session"
        )
    if req.T_world_thorax is None:
        raise ServiceError(
            422,
            "T_world_thorax: required for tracker=arm (the torso pose, 4×4 thorax → world, "
            "mm); or use tracker=upper, which fits the thorax too",
        )
    if req.sizes is not None:
        raise ServiceError(422, "sizes: for tracker=upper; tracker=arm takes 'body'")
    T = as_transform(req.T_world_thorax, "T_world_thorax")
    name, model = session_model(req, fields_set, models)
    overrides = [str(s) for s in req.config]
    if model is None and not any(s.split("=", 1)[0].strip() == "fit.prior" for s in overrides):
        overrides.append("fit.prior=none")
    try:
        cfg = load_config(TrackConfig, config_to_dict(base_cfg), overrides)
    except ConfigError as err:
        raise ServiceError(422, f"config: {err}") from None
    if model is None and cfg.fit.prior.uses_shoulder:
        raise ServiceError(
            422,
            f"config: fit.prior={cfg.fit.prior} needs a joint-limit model, but limits is null; "
            "name a loaded model or use fit.prior=none / elbow",
        )
    try:
        body = ArmBody() if req.body is None else load_body(req.body)
    except ConfigError as err:
        raise ServiceError(422, f"body: {err}") from None
    rig, cameras, viewpoints = rig_from_request(req, cfg.stereo)
    truth_init = None
    if req.initial_pose is not None:
        q = np.asarray(req.initial_pose.shoulder_quaternion_wxyz, dtype=np.float64)
        n = float(np.linalg.norm(q))
        if not math.isfinite(n) or abs(n - 1.0) > 1e-3:
            raise ServiceError(
                422,
                f"initial_pose.shoulder_quaternion_wxyz: expected a unit quaternion (w, x, y, z),"
                f" got norm {n:.6g}",
            )
        truth_init = (q / n, float(req.initial_pose.elbow_flexion_deg))
    try:
        tracker = make_tracker(
            body, cfg.fit, model, viewpoints_mm=viewpoints, truth_init=truth_init
        )
    except InputError as err:
        raise ServiceError(422, f"config: {err}") from None
    return Session(
        id=secrets.token_urlsafe(9),
        tracker=tracker,
        cfg=cfg,
        rig=rig,
        cameras=cameras,
        T_world_thorax=T,
        limits_name=name,
    )


def session_model(
    req: SessionCreate, fields_set: set[str], models: Mapping[str, Any]
) -> tuple[str | None, Any | None]:
    """The model a session body names (``limits`` left out: the default, the first loaded;
    ``null``: none), checked for the tracker.

    Raises:
        ServiceError: 404 for an unknown name, 422 for a model of another joint, side or frame.
    """
    name = req.limits if "limits" in fields_set else next(iter(models), None)
    if name is None:
        return None, None
    if name not in models:
        raise ServiceError(
            404, f"limits: no model named {name!r}; loaded models are {sorted(models)}"
        )
    try:
        check_limits_model(models[name], f"limits: model {name!r}")
    except InputError as err:
        raise ServiceError(422, str(err)) from None
    return name, models[name]


def rig_from_request(req: SessionCreate, stereo: Any) -> tuple[Rig | None, tuple[str, ...], Any]:
    """The session's rig (checked: pairs that rectify), its stereo cameras and viewpoints."""
    rig = None if req.calibration is None else read_calibration_text(req.calibration)
    if rig is None:
        return None, (), None
    if not rig.pairs:
        raise ServiceError(
            422, "calibration: no stereo pairs ('pairs' key); image frames need at least one"
        )
    from armtrack.tracker.sensing.stereo import StereoError, rig_pairs

    try:
        rig_pairs(rig, stereo)
    except (StereoError, ValueError) as err:
        raise ServiceError(422, f"calibration: a stereo pair cannot be rectified: {err}") from None
    cameras = tuple(sorted({c for pair in rig.pairs for c in pair}))
    return rig, cameras, np.stack([c.center_mm for c in rig.cameras])
