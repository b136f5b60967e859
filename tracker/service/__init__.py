"""The tracking service: joint-limit queries and arm tracking sessions over HTTP (FastAPI).

``armtrack serve`` runs :func:`create_app` with uvicorn; ``/docs`` and ``/openapi.json`` describe
every body. Conventions: quaternions ``(w, x, y, z)``, real part first; rotation matrices act on
column vectors; positions in millimetres in the world frame of :mod:`armtrack.tracker.sensing.cameras`; angles in
degrees in names ending ``_deg``; non-finite numbers are JSON ``null``; every error is
``{"detail": message}`` naming the field, what was expected and what came.

Endpoints:

* ``GET /healthz`` — status, version, loaded models (the first is the default), open sessions.
* ``POST /v1/limits/check`` — ``{"quaternions": (N, 4)}`` or ``{"matrices": (N, 3, 3)}``, optional
  ``"model"``, ``"distance": true``, ``"field": true`` → ``{"inside": (N,), "distance_deg",
  "field"}``. Also raw little-endian floats (``application/octet-stream`` with headers
  ``X-Shape: N,4`` / ``N,3,3`` and ``X-Dtype: float32|float64``; options as query parameters),
  which skips the JSON parse of the request.
* ``POST /v1/limits/project`` — the same input (optional ``"margin_deg"``) → ``{"quaternions":
  (N, 4), "moved_deg": (N,), "was_inside": (N,)}`` (+ ``"matrices"`` for matrix input).
* ``POST /v1/sessions`` — :class:`armtrack.tracker.service.schemas.SessionCreate`: calibration text (an
  OpenCV FileStorage YAML, the content of a scene's ``calibration.yaml``; optional for
  point-cloud-only sessions), body mapping, ``T_world_thorax`` (4×4 mm), ``limits`` (a model
  name; key left out: the default model; ``null``: no model, ``fit.prior=none``), ``config``
  (``KEY=VALUE`` TrackConfig overrides), ``initial_pose`` → ``{"id", "cameras", ...}`` (201).
* ``POST /v1/sessions/{id}/frames`` — a point cloud ``{"points": (N, 3)}`` (JSON; or raw
  little-endian floats, ``application/octet-stream`` with ``X-Shape: N,3``, ``X-Dtype``, the frame
  number as ``?frame=n`` and the torso pose as the header ``X-T-World-Thorax`` (JSON 4×4),
  which skips the JSON parse), or a frame-set
  of images: ``multipart/form-data`` with one PNG/JPEG file per camera (field name = camera
  name) or JSON ``{"images": {camera: base64}}``; ``frame`` (required, increasing) and optional
  ``T_world_thorax`` → ``{"pose": FramePose dict, "cloud_points", "timings_s"}``.
* ``GET /v1/sessions/{id}`` (frames so far, last pose), ``DELETE /v1/sessions/{id}``.
  An expired session answers 410, an unknown one 404.

Choices:

* **Unit norms**: quaternions whose norm is within :data:`armtrack.tracker.service.parse.UNIT_TOLERANCE`
  (1e-3) of 1 are normalised (JSON round-trips and float32 clients produce such values);
  farther ones are refused with 422 naming the row. Rotation matrices likewise (``|RᵀR − I|``).
* **Bodies are parsed by the routes**, not by pydantic (``orjson.loads`` → numpy; validating a
  nested list of 40,000 floats in pydantic costs more than the query); the pydantic models of
  :mod:`armtrack.tracker.service.schemas` document them in OpenAPI. A body without ``Content-Type`` is
  read as JSON. For big limit batches, raw float32 (``application/octet-stream``) skips the
  JSON encode and parse on both ends, which are most of the time of a 10,000-quaternion check.
* **Size limits** (413, naming the path's limit and its option): on ``Content-Length`` before
  reading, and counted while streaming for chunked bodies; per endpoint — frames
  ``--max-request-mb`` (64), limit queries ``--max-limits-mb`` (the same), session creation
  ``--max-session-mb`` (1).
* **Authentication** (:mod:`armtrack.tracker.service.security`): with a token
  (``ARMTRACK_TOKEN`` or ``--token-file``, lines ``TOKEN`` or ``NAME:TOKEN``) every path but
  ``/healthz`` needs ``Authorization: Bearer <token>`` (401 with ``WWW-Authenticate: Bearer``);
  compared in constant time, never logged. Without a token ``armtrack serve`` listens on
  loopback only. A request's client is ``token:NAME`` for a named token, else its address.
* **Session ownership**: a session belongs to the client that created it; for any other client
  its id answers 404 on every session path (as an id never created — not 403, and not 410 after
  expiry: existence is not leaked).
* **Session lifetimes**: a session expires ``--session-ttl-s`` (3600) after creation or
  ``--session-idle-s`` (600) after its last request, checked on access and by a sweep every
  30 s; an expired id answers 410, one never created (or deleted) 404. A session fitting a
  frame never expires mid-fit. At most ``--max-sessions`` (64) in all and
  ``--max-sessions-per-client`` (8) per client: 429 with ``Retry-After`` (seconds until the
  earliest idle session that would make room expires; 30 when all are busy).
* **Fit budget**: ``--fit-timeout-s`` (default none): a frame fitted longer answers 504 and
  the session stays as it was; the session takes its next frame once the abandoned thread
  ends (:mod:`armtrack.tracker.service.budget`).
* **Body timeout**: a request whose body has not fully arrived 60 s after the route started
  reading it (``create_app(body_timeout_s=...)``) answers 408 and its connection is closed: a
  client that uploads slowly or stalls half-way does not hold its connection for ever.
* **Access log**: one JSON line per request on the logger ``armtrack.tracker.service.access``
  (time, method, route template, status, duration_ms, client, session) — no headers, query
  strings or bodies; ``armtrack serve`` writes it to stderr (``--no-access-log``).
* **Shutdown**: on SIGINT/SIGTERM uvicorn stops accepting connections and waits up to
  ``--shutdown-timeout-s`` (60) for running requests, fits included, to answer; then the
  worker processes stop after the fits already sent to them. An expired or deleted session's
  state is dropped from its worker too.
* **Concurrency**: model queries run in a thread pool; each session lives in one of
  ``fit_workers`` worker processes (:mod:`armtrack.tracker.service.workers`; one torch thread
  each, ``os.nice`` ``--fit-nice`` (10) below the server), which fits its frames one at a time
  (an :class:`asyncio.Lock` per session): fits neither hold the server's GIL nor win its cores
  from the limit checks, and the event loop keeps answering (``/healthz`` included) during fits.
  A new session's body is checked in the server first
  (:func:`armtrack.tracker.service.upper_sessions.check_session`, the builder's own checks), so
  a bad one is answered at once, not behind the fits queued in a worker.
  A worker that dies is restarted; its sessions' state is lost: the frame in flight answers
  503, the sessions 410 from then on. ``create_app(fit_processes=0)`` fits in server threads.
* **Frame numbers are the client's**: requests posted at the same time reach a session in any
  order, so the service cannot number them by arrival; ``frame`` is required (422 without it)
  and must exceed the session's last (409 otherwise). A client that posts frames concurrently
  should post them in order or expect 409 for one that arrives late.
* **Models**: a session's model must be a right-shoulder model in the ISB thorax frame
  (:func:`armtrack.tracker.stages.check_limits_model`; 422 otherwise); the limit queries accept
  any loaded model.
* **Threads**: ``armtrack serve --threads 1`` (default) sets torch's and OpenCV's threads to one:
  concurrent sessions then each get a core instead of oversubscribing; raise it for a single
  client on a many-core machine.
* **Failures**: a fit that raises answers 500 with the message and leaves the session exactly as
  before the frame; bad input never changes a session.
"""

from armtrack.tracker.service.app import DEFAULT_MAX_REQUEST_BYTES, create_app, load_models
from armtrack.tracker.service.parse import UNIT_TOLERANCE, ServiceError
from armtrack.tracker.service.sessions import Session, SessionStore

__all__ = [
    "DEFAULT_MAX_REQUEST_BYTES",
    "UNIT_TOLERANCE",
    "ServiceError",
    "Session",
    "SessionStore",
    "create_app",
    "load_models",
]
