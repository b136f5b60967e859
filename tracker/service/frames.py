"""Reading a frame of a tracking session from its request: a JSON cloud or images, a raw
float cloud (``application/octet-stream``) or a multipart frame-set (one image per camera).

:func:`read_frame` is the body parser of ``POST /v1/sessions/{id}/frames``
(:mod:`armtrack.tracker.service.app`); the formats are in :mod:`armtrack.tracker.service`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from starlette.requests import Request

from armtrack.tracker.service.http import int_field, json_field, media_type
from armtrack.tracker.service.parse import (
    ServiceError,
    as_points,
    as_points_array,
    as_transform,
    decode_base64,
    loads_object,
    parse_octet_stream,
)

__all__ = ["read_frame"]


async def read_frame(
    request: Request, session: Any, max_request_bytes: int
) -> tuple[int, np.ndarray | None, dict[str, bytes] | None, np.ndarray | None]:
    """``(frame, points (N, 3) world mm or None, images {camera: file bytes} or None,
    T_world_thorax (4, 4) or None)`` from a frame request of ``session``.

    Raises:
        ServiceError: 415 for another content type, 422 for a missing or bad frame number, bad
            points, images, form fields or torso pose, 400 for a malformed body.
    """
    media = media_type(request)
    frame_raw: Any = None
    T_raw: Any = None
    points = None
    files: dict[str, bytes] | None = None
    if media == "multipart/form-data":
        n_cams = max(session.rig_cameras, 1)
        form = await request.form(
            max_files=n_cams + 8, max_fields=16, max_part_size=max_request_bytes
        )
        try:
            files = {}
            for key, value in form.multi_items():
                if isinstance(value, str):
                    if key == "frame":
                        frame_raw = int_field(value, "frame")
                    elif key == "T_world_thorax":
                        T_raw = json_field(value, "T_world_thorax")
                    else:
                        raise ServiceError(
                            422,
                            f"form field {key!r}: expected an image file (field name = "
                            "camera name) or the text fields frame, T_world_thorax",
                        )
                else:
                    if key in files:
                        raise ServiceError(422, f"images: camera {key!r} sent twice")
                    files[key] = await value.read()
        finally:
            await form.close()
    elif media == "application/octet-stream":  # a raw cloud: no JSON to parse
        points = as_points_array(parse_octet_stream(await request.body(), request.headers))
        raw_frame = request.query_params.get("frame")
        frame_raw = None if raw_frame is None else int_field(raw_frame, "frame")
        raw_T = request.headers.get("x-t-world-thorax")
        T_raw = None if raw_T is None else json_field(raw_T, "X-T-World-Thorax")
    elif media in ("application/json", ""):
        data = loads_object(await request.body())
        kinds = [k for k in ("points", "images") if k in data]
        if len(kinds) != 1:
            raise ServiceError(
                422,
                "give exactly one of 'points' (N, 3) world mm or 'images' {camera: base64}, "
                "or send a multipart frame-set",
            )
        unknown = sorted(set(data) - {"points", "images", "frame", "T_world_thorax"})
        if unknown:
            raise ServiceError(
                422, f"unknown keys {unknown}; expected points or images, frame, T_world_thorax"
            )
        frame_raw, T_raw = data.get("frame"), data.get("T_world_thorax")
        if "points" in data:
            points = as_points(data["points"])
        else:
            imgs = data["images"]
            if not isinstance(imgs, dict):
                raise ServiceError(422, "images: expected an object {camera name: base64}")
            files = {str(k): decode_base64(v, f"images[{k!r}]") for k, v in imgs.items()}
    else:
        raise ServiceError(
            415,
            f"Content-Type {media!r} not supported; send application/json (points or "
            "base64 images), application/octet-stream (a raw cloud with X-Shape N,3) or "
            "multipart/form-data (one file per camera)",
        )
    if frame_raw is None:
        session.next_frame(None)  # 422: concurrent frames arrive in any order, so number them
    if isinstance(frame_raw, bool) or not isinstance(frame_raw, int) or frame_raw < 0:
        raise ServiceError(422, f"frame: expected a non-negative integer, got {frame_raw!r}")
    T = None if T_raw is None else as_transform(T_raw, "T_world_thorax")
    return frame_raw, points, files, T
