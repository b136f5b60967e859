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
* ``POST /v1/sessions/{id}/frames`` — a point cloud ``{"points": (N, 3)}`` (JSON), or a frame-set
  of images: ``multipart/form-data`` with one PNG/JPEG file per camera (field name = camera
  name) or JSON ``{"images": {camera: base64}}``; ``frame`` (required, increasing) and optional
  ``T_world_thorax`` → ``{"pose": FramePose dict, "cloud_points", "timings_s"}``.
* ``GET /v1/sessions/{id}`` (frames so far, last pose), ``DELETE /v1/sessions/{id}``.

Choices:

* **Unit norms**: quaternions whose norm is within :data:`armtrack.tracker.service.parse.UNIT_TOLERANCE`
  (1e-3) of 1 are normalised (JSON round-trips and float32 clients produce such values);
  farther ones are refused with 422 naming the row. Rotation matrices likewise (``|RᵀR − I|``).
* **Bodies are parsed by the routes**, not by pydantic (``orjson.loads`` → numpy; validating a
  nested list of 40,000 floats in pydantic costs more than the query); the pydantic models of
  :mod:`armtrack.tracker.service.schemas` document them in OpenAPI. A body without ``Content-Type`` is
  read as JSON. For big limit batches, raw float32 (``application/octet-stream``) skips the
  JSON encode and parse on both ends, which are most of the time of a 10,000-quaternion check.
* **Size limit** (413): on ``Content-Length`` before reading, and counted while streaming for
  chunked bodies (``--max-request-mb``, default 64).
* **Concurrency**: big parses and model queries run in a thread pool; frames are fitted in a
  pool of ``fit_workers`` threads, one frame of a session at a time (an :class:`asyncio.Lock`
  per session), so the event loop keeps answering (``/healthz`` included) during fits.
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
