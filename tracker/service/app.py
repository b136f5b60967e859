"""The FastAPI application of the tracking service: routes, size limit, errors, OpenAPI.

:func:`create_app` builds one app around loaded joint-limit models and a base TrackConfig;
``armtrack serve`` runs it with uvicorn. The API and its choices: :mod:`armtrack.tracker.service`.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from armtrack.limits import __version__
from armtrack.limits.model import JointLimitModel
from armtrack.limits.rotations import geodesic_angle, quaternion_to_matrix
from armtrack.tracker.fitting.sequence import TrackConfig
from armtrack.tracker.service import schemas as S
from armtrack.tracker.service.budget import fit_under_budget
from armtrack.tracker.service.frames import read_frame
from armtrack.tracker.service.http import (
    BodySizeLimit,
    BodyTimeout,
    client_of,
    doc_body,
    error_response,
    format_validation,
    json_response,
    media_type,
    thread_setter,
)
from armtrack.tracker.service.parse import (
    ServiceError,
    as_array,
    as_orientations,
    loads_object,
    parse_octet_stream,
)
from armtrack.tracker.service.security import AccessLog, BearerAuth
from armtrack.tracker.service.sessions import SessionStore
from armtrack.tracker.service.upper_sessions import build_any_session, check_session
from armtrack.tracker.service.workers import FitPool

__all__ = ["DEFAULT_MAX_REQUEST_BYTES", "create_app", "load_models"]

log = logging.getLogger(__name__)

#: Default request size limit: 64 MiB (a 4-camera frame-set of 640×480 PNGs is about 2 MiB).
DEFAULT_MAX_REQUEST_BYTES = 64 * 1024 * 1024
#: Default body limit of ``POST /v1/sessions``: 1 MiB (a calibration is a few kB).
DEFAULT_MAX_SESSION_BYTES = 1024 * 1024
_LOOKUP_WARM_BATCH = 50_000  # JointLimitModel builds its contains() lookup grid at this size


def load_models(models: Mapping[str, JointLimitModel | str | Path]) -> dict[str, JointLimitModel]:
    """Models by name, loading those given as paths (any side).

    Raises:
        ModelFileError: a file is missing or not a model (the message names the file).
    """
    out: dict[str, JointLimitModel] = {}
    for name, m in models.items():
        if not str(name) or "/" in str(name):
            raise ValueError(f"model name {name!r}: expected a non-empty name without '/'")
        out[str(name)] = m if isinstance(m, JointLimitModel) else JointLimitModel.load(m)
    return out


_ERRORS: dict[int | str, dict[str, Any]] = {
    c: {"model": S.ErrorResponse}
    for c in (400, 401, 404, 408, 409, 410, 413, 415, 422, 429, 500, 504)
}


def create_app(
    models: Mapping[str, JointLimitModel | str | Path],
    track_config: TrackConfig | None = None,
    max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
    *,
    max_sessions: int = 64,
    fit_workers: int | None = None,
    threads: int | None = None,
    warm_lookup: bool = True,
    tokens: Mapping[str, str] | None = None,
    max_sessions_per_client: int | None = 8,
    session_ttl_s: float = 3600.0,
    session_idle_s: float = 600.0,
    sweep_interval_s: float = 30.0,
    clock: Callable[[], float] = time.monotonic,
    max_limits_bytes: int | None = None,
    max_session_bytes: int | None = None,
    fit_timeout_s: float | None = None,
    body_timeout_s: float | None = 60.0,
    fit_processes: int | None = None,
    fit_nice: int = 10,
    fit_idle: bool = True,
    inline_check_max: int = 16384,
) -> FastAPI:
    """Build the tracking service's FastAPI app.

    Args:
        models: joint-limit models by name (objects or model-file paths); the first is the
            default for requests that name none. May be empty (then sessions track without
            limits and the limit endpoints answer 404).
        track_config: the base TrackConfig of every session (default ``TrackConfig()``);
            sessions apply their ``config`` overrides over it.
        max_request_bytes: larger request bodies get 413 (checked on ``Content-Length`` and
            while streaming); the limit of frames and of the paths below left ``None``.
        max_limits_bytes: the body limit of ``/v1/limits/check`` and ``/v1/limits/project``
            (``None``: ``max_request_bytes``).
        max_session_bytes: the body limit of ``POST /v1/sessions`` (``None``: 1 MiB, at most
            ``max_request_bytes``).
        fit_timeout_s: a frame whose fit runs longer answers 504 and leaves the session as it
            was (``None``: no limit). The fit's thread runs on until the fit ends (Python
            cannot stop it) and the session accepts its next frame after that.
        body_timeout_s: a request whose body has not fully arrived this many seconds after
            the route started reading it answers 408 (``None``: no limit): slow or stalled
            uploads do not hold connections for ever.
        max_sessions: open sessions allowed at once, all clients together (429 beyond).
        fit_workers: frames fitted at the same time (default: CPU count, at most 4). Frames of
            one session are always fitted one after another.
        fit_processes: worker processes that hold the sessions and fit their frames
            (:mod:`armtrack.tracker.service.workers`; ``None``: ``fit_workers``); 0 fits in
            threads of the server's own process (then fits compete with the limit checks
            for the GIL).
        fit_nice: how much lower the worker processes' CPU priority is (``os.nice``), so
            that request handlers win the cores over fits.
        fit_idle: also run the worker processes in Linux's idle scheduling class
            (``SCHED_IDLE``; ignored where there is none): fits then use only the CPU time
            the request handlers leave (docs/service.md says why).
        threads: set torch's intra-op threads and OpenCV's threads to this (process-wide);
            ``None`` leaves them as they are. ``armtrack serve`` passes 1 by default: parallel
            sessions then use one core each instead of fighting over all of them.
        inline_check_max: ``/v1/limits/check`` requests of at most this many orientations
            without ``distance`` are answered on the event loop (a few milliseconds) instead of
            in a worker thread, where each of the check's many small torch calls must win the
            GIL back from the loop (docs/service.md). 0: always in a thread.
        warm_lookup: build each model's ``contains`` lookup grid now (a second or two per
            model), so that limit checks of any batch size use it.
        tokens: bearer tokens accepted, ``{token: client name}`` (name ``""``: clients are
            told apart by address); ``None`` or empty: no authentication (loopback use only —
            ``armtrack serve`` refuses other addresses without a token). ``/healthz`` is open.
        max_sessions_per_client: open sessions per client identity (``None``: no cap but
            ``max_sessions``).
        session_ttl_s: a session's lifetime, seconds (410 after).
        session_idle_s: a session's idle timeout, seconds (410 after).
        sweep_interval_s: how often expired sessions are dropped in the background, seconds.
        clock: monotonic seconds for the session lifetimes (injectable for tests).

    Raises:
        ModelFileError: a model path cannot be loaded.
        ValueError: a bad limit or count.
    """
    limits_bytes = max_request_bytes if max_limits_bytes is None else max_limits_bytes
    session_bytes = (
        min(max_request_bytes, DEFAULT_MAX_SESSION_BYTES)
        if max_session_bytes is None
        else max_session_bytes
    )
    for name, v in (
        ("max_request_bytes", max_request_bytes),
        ("max_limits_bytes", limits_bytes),
        ("max_session_bytes", session_bytes),
    ):
        if v < 1024:
            raise ValueError(f"{name}: expected at least 1024, got {v}")
    if body_timeout_s is not None and not (math.isfinite(body_timeout_s) and body_timeout_s > 0):
        raise ValueError(
            f"body_timeout_s: expected a positive number or None, got {body_timeout_s}"
        )
    if fit_timeout_s is not None and not (math.isfinite(fit_timeout_s) and fit_timeout_s > 0):
        raise ValueError(f"fit_timeout_s: expected a positive number or None, got {fit_timeout_s}")
    body_routes = {
        "/v1/limits/check": (int(limits_bytes), "--max-limits-mb"),
        "/v1/limits/project": (int(limits_bytes), "--max-limits-mb"),
        "/v1/sessions": (int(session_bytes), "--max-session-mb"),
    }
    loaded = load_models(models)
    base_cfg = TrackConfig() if track_config is None else track_config
    if threads is not None:
        import cv2

        cv2.setNumThreads(int(threads))
    set_threads = thread_setter(threads)
    set_threads()
    workers = int(fit_workers or min(4, os.cpu_count() or 1))
    processes = workers if fit_processes is None else int(fit_processes)
    if processes < 0:
        raise ValueError(f"fit_processes: expected 0 or more, got {fit_processes}")
    if inline_check_max < 0:
        raise ValueError(f"inline_check_max: expected 0 or more, got {inline_check_max}")
    pool = (  # built before the lookup grids: the workers get the models as loaded
        FitPool(
            processes,
            loaded,
            base_cfg,
            threads=1 if threads is None else int(threads),
            nice=fit_nice,
            idle=fit_idle,
            on_lost=lambda ids, why: store.expire(ids, why),
        )
        if processes
        else None
    )
    if warm_lookup:
        ident = torch.zeros(_LOOKUP_WARM_BATCH, 4, dtype=torch.float64)
        ident[:, 0] = 1.0
        for m in loaded.values():
            m.contains(ident)
    if not (math.isfinite(sweep_interval_s) and sweep_interval_s > 0):
        raise ValueError(f"sweep_interval_s: expected a positive number, got {sweep_interval_s}")
    store = SessionStore(
        max_sessions,
        per_client=max_sessions_per_client,
        ttl_s=session_ttl_s,
        idle_s=session_idle_s,
        clock=clock,
        on_close=lambda s: s.close(),
    )
    executor = ThreadPoolExecutor(  # with worker processes, its threads only wait for them
        max_workers=workers if pool is None else max(workers, max_sessions),
        thread_name_prefix="armtrack-fit",
        initializer=set_threads,
    )
    registry: dict[str, Any] = {}

    @asynccontextmanager
    async def lifespan(app: FastAPI):  # type: ignore[no-untyped-def]
        # Everything loaded so far (torch, models, the app) lives as long as the server: move it
        # out of the garbage collector's reach, so that the full collections which a big JSON
        # body (50,000 objects for 10,000 quaternions) triggers do not rescan it.
        gc.collect()
        gc.freeze()

        async def sweep_forever() -> None:
            while True:
                await asyncio.sleep(sweep_interval_s)
                store.sweep()

        if pool is not None:
            await asyncio.to_thread(pool.start)
        sweeper = asyncio.create_task(sweep_forever())
        try:
            yield
        finally:
            sweeper.cancel()
            if pool is not None:  # after uvicorn's wait for running requests: fits are done
                await asyncio.to_thread(pool.close)
            executor.shutdown(wait=False, cancel_futures=True)
            gc.unfreeze()

    app = FastAPI(
        title="armtrack tracking service",
        version=__version__,
        description=S.DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.models, app.state.sessions, app.state.executor = loaded, store, executor
    app.state.fit_pool = pool
    app.add_middleware(BodyTimeout, timeout_s=body_timeout_s)
    app.add_middleware(BodySizeLimit, limit=max_request_bytes, routes=body_routes)
    app.add_middleware(BearerAuth, tokens=tokens)  # before the body is read
    app.add_middleware(AccessLog)  # outermost: it logs the 401s and 413s too

    @app.exception_handler(ServiceError)
    async def _on_service_error(request: Request, exc: ServiceError) -> Response:
        response = error_response(exc.status, exc.message)
        response.headers.update(exc.headers)
        return response

    @app.exception_handler(RequestValidationError)
    async def _on_validation_error(request: Request, exc: RequestValidationError) -> Response:
        return error_response(422, format_validation(exc.errors()))

    @app.exception_handler(StarletteHTTPException)
    async def _on_http_error(request: Request, exc: StarletteHTTPException) -> Response:
        return error_response(exc.status_code, str(exc.detail))

    @app.exception_handler(Exception)
    async def _on_internal_error(request: Request, exc: Exception) -> Response:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(500, f"internal error: {type(exc).__name__}: {exc}")

    def pick_model(name: str | None) -> tuple[str, JointLimitModel]:
        if not loaded:
            raise ServiceError(
                404, "no joint-limit models are loaded; start the server with --limits MODEL.json"
            )
        if name is None:
            name = next(iter(loaded))
        if name not in loaded:
            raise ServiceError(404, f"model {name!r} not found; loaded models are {sorted(loaded)}")
        return name, loaded[name]

    async def read_orientations(
        request: Request, options: dict[str, Any], allowed: tuple[str, ...]
    ) -> tuple[np.ndarray, bool, dict[str, Any]]:
        """(unit quaternions (N, 4) float64, whether matrices came, options merged)."""
        media = media_type(request)
        body = await request.body()
        if media == "application/octet-stream":
            a = parse_octet_stream(body, request.headers)
            return as_orientations(a, "body"), a.ndim == 3, options
        if media not in ("application/json", ""):
            raise ServiceError(
                415,
                f"Content-Type {media!r} not supported; send application/json or "
                "application/octet-stream (with X-Shape)",
            )
        data = loads_object(body)
        unknown = sorted(set(data) - {"model", "quaternions", "matrices", *allowed})
        if unknown:
            raise ServiceError(
                422,
                f"unknown keys {unknown}; expected model, quaternions or matrices, "
                f"{', '.join(allowed)}",
            )
        if ("quaternions" in data) == ("matrices" in data):
            raise ServiceError(
                422, "give exactly one of 'quaternions' (N, 4) (w, x, y, z) or 'matrices' (N, 3, 3)"
            )
        merged = dict(options)
        merged.update({k: data[k] for k in ("model", *allowed) if k in data})
        if "quaternions" in data:
            a = as_array(data["quaternions"], "quaternions", (4,), "quaternions (w, x, y, z)")
            return as_orientations(a, "quaternions"), False, merged
        a = as_array(data["matrices"], "matrices", (3, 3), "rotation matrices")
        return as_orientations(a, "matrices"), True, merged

    def _flag(options: dict[str, Any], key: str) -> bool:
        v = options.get(key, False)
        if not isinstance(v, bool):
            raise ServiceError(422, f"{key}: expected true or false, got {v!r}")
        return v

    @app.get("/healthz", response_model=S.Health, tags=["service"])
    async def healthz() -> Response:
        """Liveness and what is loaded."""
        return json_response(
            {
                "status": "ok",
                "version": __version__,
                "models": {
                    n: {"side": m.side, "method": m.method, "primitives": m.blobs.n_primitives}
                    for n, m in loaded.items()
                },
                "default_model": next(iter(loaded), None),
                "sessions": len(store),
                "max_request_bytes": max_request_bytes,
                "body_limits": {
                    **{p: n for p, (n, _) in body_routes.items()},
                    "/v1/sessions/{session_id}/frames": max_request_bytes,
                },
                "fit_timeout_s": fit_timeout_s,
                "torch_threads": torch.get_num_threads(),
                "fit_workers": workers,
                "fit_processes": processes,
            }
        )

    @app.post(
        "/v1/limits/check",
        response_model=S.CheckResponse,
        responses=_ERRORS,
        tags=["limits"],
        openapi_extra=doc_body(
            registry, {"application/json": S.CheckRequest, "application/octet-stream": S.OCTET_BODY}
        ),
    )
    async def limits_check(
        request: Request,
        model: str | None = Query(None, description="Model name (default: the first)."),
        distance: bool = Query(False, description="Also return distance_deg."),
        field: bool = Query(False, description="Also return the field value."),
    ) -> Response:
        """Whether each orientation is inside the model's valid set (``JointLimitModel.contains``),
        optionally with the signed angle to the boundary and the field value.

        JSON keys override the query parameters."""
        opts = {"model": model, "distance": distance, "field": field}
        q, _, opts = await read_orientations(request, opts, ("distance", "field"))
        name, m = pick_model(opts["model"])
        want_d, want_f = _flag(opts, "distance"), _flag(opts, "field")

        def compute() -> dict[str, Any]:
            set_threads()
            t = torch.from_numpy(q)
            out: dict[str, Any] = {"model": name, "n": len(q)}
            out["inside"] = m.contains(t).numpy()
            if want_d:
                out["distance_deg"] = m.distance_deg(t).numpy()
            if want_f:
                out["field"] = m.field(t).numpy()
            return out

        if not want_d and len(q) <= inline_check_max:
            return json_response(compute())
        return json_response(await run_in_threadpool(compute))

    @app.post(
        "/v1/limits/project",
        response_model=S.ProjectResponse,
        responses=_ERRORS,
        tags=["limits"],
        openapi_extra=doc_body(
            registry,
            {"application/json": S.ProjectRequest, "application/octet-stream": S.OCTET_BODY},
        ),
    )
    async def limits_project(
        request: Request,
        model: str | None = Query(None, description="Model name (default: the first)."),
        margin_deg: float | None = Query(None, ge=0.0, le=45.0, description="Margin, degrees."),
    ) -> Response:
        """The closest valid orientation for each input (``JointLimitModel.project``) and the
        geodesic angle moved; valid inputs come back unchanged.

        JSON keys override the query parameters."""
        opts = {"model": model, "margin_deg": margin_deg}
        q, matrices, opts = await read_orientations(request, opts, ("margin_deg",))
        name, m = pick_model(opts["model"])
        margin = opts.get("margin_deg")
        if margin is not None and (
            isinstance(margin, bool)
            or not isinstance(margin, int | float)
            or not 0.0 <= margin <= 45.0
        ):
            raise ServiceError(422, f"margin_deg: expected a number in [0, 45], got {margin!r}")

        def compute() -> dict[str, Any]:
            set_threads()
            t = torch.from_numpy(q)
            p = m.project(t, margin_deg=margin)
            out: dict[str, Any] = {"model": name, "n": len(q), "quaternions": p.numpy()}
            if matrices:
                out["matrices"] = quaternion_to_matrix(p).numpy() if len(q) else []
            out["moved_deg"] = torch.rad2deg(geodesic_angle(t, p)).numpy()
            out["was_inside"] = m.contains(t).numpy()
            return out

        return json_response(await run_in_threadpool(compute))

    @app.post(
        "/v1/sessions",
        status_code=201,
        response_model=S.SessionCreated,
        responses=_ERRORS,
        tags=["sessions"],
        openapi_extra=doc_body(registry, {"application/json": S.SessionCreate}),
    )
    async def create_session(request: Request) -> Response:
        """Open a tracking session: calibration text, body, torso pose, model, config overrides."""
        data = loads_object(await request.body())
        try:
            req = S.SessionCreate.model_validate(data)
        except ValidationError as err:
            raise ServiceError(422, format_validation(err.errors())) from None
        fields = set(req.model_fields_set)
        if pool is None:
            session: Any = await run_in_threadpool(build_any_session, req, fields, loaded, base_cfg)
        else:  # a bad body is answered here, not behind the fits queued in a worker
            await run_in_threadpool(check_session, req, fields, loaded, base_cfg)
            session = await run_in_threadpool(pool.create, data, fields)
        try:
            store.add(session, client_of(request))
        except ServiceError:
            session.close()
            raise
        request.state.session = session.id
        return json_response(
            {
                "id": session.id,
                "cameras": list(session.cameras),
                "limits": session.limits_name,
                "prior": session.prior,
                "tracker": session.kind,
                "config": session.config,
            },
            201,
        )

    @app.get(
        "/v1/sessions/{session_id}",
        response_model=S.SessionInfo,
        responses=_ERRORS,
        tags=["sessions"],
    )
    async def get_session(session_id: str, request: Request) -> Response:
        """Frames so far and the last pose (404 for another client's session)."""
        return json_response(store.get(session_id, client_of(request)).info())

    @app.delete("/v1/sessions/{session_id}", responses=_ERRORS, tags=["sessions"])
    async def delete_session(session_id: str, request: Request) -> Response:
        """Close a session (a frame being fitted finishes, its answer is still sent)."""
        s = store.remove(session_id, client_of(request))
        return json_response({"deleted": s.id, "frames": s.frames})

    @app.post(
        "/v1/sessions/{session_id}/frames",
        response_model=S.FrameResponse,
        responses=_ERRORS,
        tags=["sessions"],
        description=S.FRAME_DESCRIPTION,
        openapi_extra=doc_body(
            registry,
            {
                "application/json": {
                    "oneOf": [
                        {"$ref": "#/components/schemas/FramePointsRequest"},
                        {"$ref": "#/components/schemas/FrameImagesRequest"},
                    ]
                },
                "application/octet-stream": S.OCTET_CLOUD,
                "multipart/form-data": {
                    "type": "object",
                    "description": "One file per camera of the session (field name = camera "
                    "name, PNG or JPEG); the text field 'frame' (integer, required: frames "
                    "in increasing order) and optionally 'T_world_thorax' (JSON 4×4).",
                    "additionalProperties": {"type": "string", "format": "binary"},
                },
            },
        )
        | {"parameters": S.OCTET_CLOUD_PARAMETERS},
    )
    async def post_frame(session_id: str, request: Request) -> Response:
        """Fit one frame, warm-started from the session's last (the formats: the OpenAPI
        description, :data:`armtrack.tracker.service.schemas.FRAME_DESCRIPTION`)."""
        session = store.get(session_id, client_of(request))
        frame_raw, points, files, T = await read_frame(request, session, max_request_bytes)
        result = await fit_under_budget(
            session, store, executor, frame_raw, (points, files, T), fit_timeout_s
        )
        return json_response(result)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            doc = get_openapi(
                title=app.title,
                version=app.version,
                description=app.description,
                routes=app.routes,
            )
            comps = doc.setdefault("components", {}).setdefault("schemas", {})
            for k, v in registry.items():
                comps.setdefault(k, v)
            for k in ("FramePointsRequest", "FrameImagesRequest"):
                model = getattr(S, k)
                schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
                for dk, dv in schema.pop("$defs", {}).items():
                    comps.setdefault(dk, dv)
                comps.setdefault(k, schema)
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
