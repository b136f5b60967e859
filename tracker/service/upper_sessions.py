"""Upper-body tracking sessions of the service (``tracker: upper`` in ``POST /v1/sessions``).

An :class:`armtrack.tracker.fitting.upper_track.UpperBodyTracker` per session, fitted to each
frame's cloud (from stereo and background removal for image frames); its sizes are given or the
anthropometric prior's mean (a live session has no frames ahead to calibrate on).
"""

from __future__ import annotations

import secrets
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from armtrack.config import ConfigError, config_to_dict, load_config
from armtrack.tracker.service.parse import ServiceError
from armtrack.tracker.service.schemas import SessionCreate
from armtrack.tracker.service.sessions import (
    Session,
    build_session,
    rig_from_request,
    session_model,
)

__all__ = ["build_any_session", "build_upper_session", "check_session"]


def build_upper_session(
    req: SessionCreate, fields_set: set[str], models: Mapping[str, Any]
) -> Session:
    """An upper-body session: :func:`armtrack.tracker.service.sessions.build_session` with
    ``tracker: upper`` (a right-shoulder model or none, :class:`UpperRunConfig` overrides, the
    sizes given or the prior's mean, the calibration's rig).

    Raises:
        ServiceError: 404 for an unknown model, 422 for arm-only fields, a model of another
            joint, side or frame, a bad override, bad sizes or a bad calibration.
    """
    from armtrack.tracker.fitting.upper_body import (
        UpperBodySizes,
        anthropometric_prior,
        sizes_from_tensor,
    )
    from armtrack.tracker.fitting.upper_track import UpperBodyTracker
    from armtrack.tracker.stages.upper_track import UpperRunConfig, load_upper_run_config

    if req.body is not None or req.initial_pose is not None:
        raise ServiceError(
            422,
            "body / initial_pose: for tracker=arm; tracker=upper takes 'sizes' and searches "
            "its first frame",
        )
    name, model = session_model(req, fields_set, models)
    overrides = [str(s) for s in req.config]
    if model is None and not any(
        s.split("=", 1)[0].strip() == "track.fit.use_limits" for s in overrides
    ):
        overrides.append("track.fit.use_limits=false")
    try:
        base = load_upper_run_config()
        cfg = load_config(UpperRunConfig, config_to_dict(base), overrides)
    except ConfigError as err:
        raise ServiceError(422, f"config: {err}") from None
    if model is None and cfg.track.fit.use_limits:
        raise ServiceError(
            422,
            "config: track.fit.use_limits=true needs a joint-limit model, but limits is null; "
            "name a loaded model or set track.fit.use_limits=false",
        )
    try:
        sizes = (
            sizes_from_tensor(torch.as_tensor(anthropometric_prior().mean))
            if req.sizes is None
            else load_config(UpperBodySizes, req.sizes)
        )
    except (ConfigError, ValueError) as err:
        raise ServiceError(422, f"sizes: {err}") from None
    rig, cameras, viewpoints = rig_from_request(req, cfg.stereo)
    tracker = UpperBodyTracker(sizes, cfg.track, model, viewpoints_mm=viewpoints)
    return Session(
        id=secrets.token_urlsafe(9),
        tracker=tracker,
        cfg=cfg,
        rig=rig,
        cameras=cameras,
        T_world_thorax=np.eye(4),
        limits_name=name,
        kind="upper",
    )


def build_any_session(
    req: SessionCreate, fields_set: set[str], models: Mapping[str, Any], base_cfg: Any
) -> Session:
    """The session a ``POST /v1/sessions`` body asks for: :func:`build_upper_session` for
    ``tracker: upper``, else :func:`armtrack.tracker.service.sessions.build_session` over the
    server's TrackConfig ``base_cfg``."""
    if req.tracker == "upper":
        return build_upper_session(req, fields_set, models)
    return build_session(req, fields_set, models, base_cfg)


def check_session(
    req: SessionCreate, fields_set: set[str], models: Mapping[str, Any], base_cfg: Any
) -> None:
    """Every check of :func:`build_any_session` (model, config overrides, sizes or body, torso
    and initial pose, calibration, its camera names and stereo pairs), by building the session
    and dropping it: building fits nothing, so this is cheap. The server runs it before sending
    a body to a fit worker process, so that a bad body is answered at once rather than behind
    the fits queued in that worker.

    Raises:
        ServiceError: as :func:`build_any_session` (404 for an unknown model, 422 otherwise).
    """
    build_any_session(req, fields_set, models, base_cfg).close()
