"""Request and response schemas of the tracking service (pydantic: validation and OpenAPI).

Small bodies (a new session) are validated with these models; the big ones are parsed by
:mod:`armtrack.tracker.service.parse` and documented here only (why: :mod:`armtrack.tracker.service`).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "DESCRIPTION",
    "FRAME_DESCRIPTION",
    "OCTET_BODY",
    "OCTET_CLOUD",
    "OCTET_CLOUD_PARAMETERS",
    "CheckRequest",
    "CheckResponse",
    "ErrorResponse",
    "FrameImagesRequest",
    "FramePointsRequest",
    "FramePoseModel",
    "FrameResponse",
    "Health",
    "InitialPose",
    "ProjectRequest",
    "ProjectResponse",
    "SessionCreate",
    "SessionCreated",
    "SessionInfo",
    "UpperFramePoseModel",
]

_FORBID = ConfigDict(extra="forbid")

Quaternions = list[list[float]]
Matrices = list[list[list[float]]]
Matrix4 = list[list[float]]

_FRAME = (
    "Frame number, required, greater than the session's last (409 otherwise): requests posted "
    "at the same time arrive in any order, so the client numbers its frames."
)


class ErrorResponse(BaseModel):
    """Every 4xx / 5xx answer: what went wrong and what to do."""

    detail: str = Field(
        description="The problem, naming the field, what was expected and what came."
    )


class Health(BaseModel):
    """``GET /healthz``."""

    status: str = Field(description="'ok' while the server answers.")
    version: str = Field(description="armtrack version.")
    models: dict[str, dict[str, Any]] = Field(
        description="Loaded joint-limit models by name: side, method, primitives; the first is "
        "the default."
    )
    default_model: str | None = Field(description="Name used when a request names no model.")
    sessions: int = Field(description="Open tracking sessions.")
    max_request_bytes: int = Field(description="Largest accepted request body, bytes.")
    body_limits: dict[str, int] = Field(description="Largest accepted body by path, bytes.")
    fit_timeout_s: float | None = Field(description="A fit's time budget (504 beyond), s.")
    torch_threads: int = Field(description="torch intra-op threads of this process.")
    fit_workers: int = Field(description="Frames fitted at the same time.")
    fit_processes: int = Field(
        description="Worker processes holding the sessions (0: fitted in server threads)."
    )


class _Orientations(BaseModel):
    model_config = _FORBID

    model: str | None = Field(
        None, description="Name of a loaded model (GET /healthz); default: the first one."
    )
    quaternions: Quaternions | None = Field(
        None,
        description="(N, 4) unit quaternions (w, x, y, z); norms within 1e-3 of 1 are "
        "normalised, others refused (422). Give this or `matrices`.",
    )
    matrices: Matrices | None = Field(
        None,
        description="(N, 3, 3) rotation matrices (column vectors); |RᵀR − I| within 1e-3, "
        "det +1. Give this or `quaternions`.",
    )


class CheckRequest(_Orientations):
    """``POST /v1/limits/check`` JSON body (or a raw float array, see the endpoint)."""

    distance: bool = Field(
        False, description="Also return the signed angle to the boundary (> 0 inside), degrees."
    )
    field: bool = Field(False, description="Also return the field value f (>= 1 inside).")


class CheckResponse(BaseModel):
    """``POST /v1/limits/check`` answer, one entry per input orientation."""

    model: str
    n: int = Field(description="Number of orientations N.")
    inside: list[bool] = Field(description="(N,) whether each orientation is humanly possible.")
    distance_deg: list[float] | None = Field(
        None, description="(N,) signed angle to the boundary in degrees (with distance=true)."
    )
    field: list[float] | None = Field(None, description="(N,) field values (with field=true).")


class ProjectRequest(_Orientations):
    """``POST /v1/limits/project`` JSON body (or a raw float array, see the endpoint)."""

    margin_deg: float | None = Field(
        None,
        ge=0.0,
        le=45.0,
        description="Land this far inside the boundary, degrees (default: the model's).",
    )


class ProjectResponse(BaseModel):
    """``POST /v1/limits/project`` answer."""

    model: str
    n: int
    quaternions: Quaternions = Field(
        description="(N, 4) the closest valid orientations (w, x, y, z), on the input's "
        "hemisphere; inside inputs come back unchanged (normalised)."
    )
    matrices: Matrices | None = Field(
        None, description="(N, 3, 3) the same as matrices, when the input was matrices."
    )
    moved_deg: list[float] = Field(description="(N,) geodesic angle moved, degrees.")
    was_inside: list[bool] = Field(description="(N,) whether the input was already valid.")


class InitialPose(BaseModel):
    """The first frame's pose, when known (else the first frame is found by search)."""

    model_config = _FORBID

    shoulder_quaternion_wxyz: list[float] = Field(
        min_length=4, max_length=4, description="Shoulder rotation (w, x, y, z), ISB thorax frame."
    )
    elbow_flexion_deg: float = Field(ge=-180.0, le=180.0)


class SessionCreate(BaseModel):
    """``POST /v1/sessions`` JSON body."""

    model_config = _FORBID

    calibration: str | None = Field(
        None,
        description="The rig's calibration: the text of an OpenCV FileStorage YAML file as "
        "written by tracker.cameras.write_calibration (a scene's calibration.yaml). Needed for "
        "image frames; point-cloud frames work without it.",
    )
    tracker: Literal["arm", "upper"] = Field(
        "arm",
        description="arm: the single arm, the torso pose given (T_world_thorax); upper: thorax "
        "and both arms fitted from the data alone (sizes given or the prior's mean; image "
        "frames have their background removed, point frames must hold the body only).",
    )
    body: dict[str, Any] | None = Field(
        None,
        description="Arm sizes as in configs/body/default.yaml (tracker.body.ArmBody); "
        "default: ArmBody(). For tracker=arm only.",
    )
    sizes: dict[str, Any] | None = Field(
        None,
        description="Upper-body sizes (tracker.fitting.upper_body.UpperBodySizes fields, mm) "
        "for tracker=upper; default: the anthropometric prior's mean (a 1750 mm adult).",
    )
    T_world_thorax: Matrix4 | None = Field(
        None,
        description="4×4 torso pose, thorax → world, mm; required for tracker=arm (frames may "
        "send their own); not used by tracker=upper.",
    )
    limits: str | None = Field(
        None,
        description="Joint-limit model by name (GET /healthz). Leave the key out for the "
        "default model; null tracks without it (fit.prior=none unless `config` sets elbow).",
    )
    config: list[str] = Field(
        default_factory=list,
        description="Overrides KEY=VALUE as for `armtrack track --set`: of the TrackConfig "
        "(tracker=arm, e.g. 'fit.max_iter=20', over the server's --config) or of the "
        "UpperRunConfig (tracker=upper, e.g. 'track.max_points=800', over "
        "configs/track/upper.yaml).",
    )
    initial_pose: InitialPose | None = Field(
        None, description="First frame's pose (used by fit.init auto/truth); default: search."
    )


class SessionCreated(BaseModel):
    """``POST /v1/sessions`` answer."""

    id: str
    cameras: list[str] = Field(description="Camera names an image frame-set must carry.")
    limits: str | None
    prior: str = Field(
        description="The resolved fit.prior (tracker=arm); 'limits' or 'none' (tracker=upper)."
    )
    tracker: str = Field("arm", description="arm or upper.")
    config: dict[str, Any] = Field(description="The resolved TrackConfig or UpperRunConfig.")


class FramePoseModel(BaseModel):
    """One frame's pose (tracker.track.FramePose; NaN → null)."""

    frame: int
    shoulder_quaternion_wxyz: list[float | None]
    elbow_flexion_deg: float | None
    shoulder_mm: list[float | None]
    elbow_mm: list[float | None]
    wrist_mm: list[float | None]
    cost: float | None
    data_cost: float | None
    shoulder_prior: float | None
    elbow_prior: float | None
    limit_field: float | None
    iterations: int
    status: str = Field(description="tracker.fit.STATUSES, or no_data.")
    n_points: int
    init: str = Field(description="warm, search, truth, carry or none.")
    fit_time_s: float


class UpperFramePoseModel(BaseModel):
    """One frame of the upper body (tracker.fitting.upper_track.UpperFramePose; NaN → null;
    sides right then left)."""

    frame: int
    status: str = Field(description="ok, reinit, lost or no_data.")
    init: str = Field(description="warm, search, carry or failed.")
    thorax_rotvec_rad: list[float | None]
    thorax_translation_mm: list[float | None]
    shoulder_quaternion_wxyz: list[list[float | None]]
    elbow_flexion_deg: list[float | None]
    pronation_deg: list[float | None]
    joints_mm: dict[str, list[float | None]]
    objective: float | None
    terms: dict[str, float | None]
    unexplained: float | None
    limit_field: list[float | None]
    n_points: int
    starts: int
    iterations: int
    fit_time_s: float


class SessionInfo(BaseModel):
    """``GET /v1/sessions/{id}`` answer."""

    id: str
    frames: int = Field(description="Frames fitted so far.")
    last_frame: int | None
    last_pose: FramePoseModel | UpperFramePoseModel | None
    cameras: list[str]
    limits: str | None
    prior: str
    busy: bool = Field(description="Whether a frame is being fitted right now.")


class FramePointsRequest(BaseModel):
    """``POST /v1/sessions/{id}/frames`` JSON body with a point cloud."""

    model_config = _FORBID

    points: list[list[float]] = Field(description="(N, 3) world points, mm.")
    frame: int = Field(ge=0, description=_FRAME)
    T_world_thorax: Matrix4 | None = Field(
        None, description="This frame's torso pose (default: the session's)."
    )


class FrameImagesRequest(BaseModel):
    """``POST /v1/sessions/{id}/frames`` JSON body with a frame-set of images (base64)."""

    model_config = _FORBID

    images: dict[str, str] = Field(
        description="camera name → base64 of its PNG or JPEG file, one per camera of the rig."
    )
    frame: int = Field(ge=0, description=_FRAME)
    T_world_thorax: Matrix4 | None = None


class FrameResponse(BaseModel):
    """``POST /v1/sessions/{id}/frames`` answer."""

    session: str
    frame: int
    pose: FramePoseModel | UpperFramePoseModel
    cloud_points: int = Field(description="Points in the frame's cloud (before arm selection).")
    timings_s: dict[str, float] = Field(description="decode, stereo, fit seconds in the server.")


#: OpenAPI schema of a raw-float cloud frame (``POST /v1/sessions/{id}/frames``).
OCTET_CLOUD = {
    "type": "string",
    "format": "binary",
    "description": "A point cloud as raw little-endian floats, (N, 3) world mm, row-major; "
    "headers X-Shape ('N,3') and X-Dtype (float32 default, float64); the query parameter "
    "'frame' (required, increasing) and optionally the header X-T-World-Thorax (JSON 4×4).",
}
#: OpenAPI parameters of a raw-float cloud frame: read by the route only for
#: ``application/octet-stream`` bodies (JSON and multipart frames carry them in the body).
OCTET_CLOUD_PARAMETERS = [
    {
        "name": "frame",
        "in": "query",
        "required": False,
        "description": "application/octet-stream only (required there): the frame number, "
        "increasing. JSON and multipart frames give 'frame' in the body.",
        "schema": {"type": "integer", "minimum": 0},
        "example": 7,
    },
    {
        "name": "X-Shape",
        "in": "header",
        "required": False,
        "description": "application/octet-stream only (required there): the cloud's shape "
        "'N,3' (N points, x y z in world mm).",
        "schema": {"type": "string", "pattern": "^[0-9]+,3$"},
        "example": "2000,3",
    },
    {
        "name": "X-Dtype",
        "in": "header",
        "required": False,
        "description": "application/octet-stream only: float32 (the default) or float64, "
        "little-endian.",
        "schema": {"type": "string", "enum": ["float32", "float64"], "default": "float32"},
    },
    {
        "name": "X-T-World-Thorax",
        "in": "header",
        "required": False,
        "description": "application/octet-stream only, optional: this frame's torso pose, a "
        "JSON 4×4 rigid transform thorax → world in mm (tracker=arm; default: the session's).",
        "schema": {"type": "string"},
        "example": "[[0,0,1,-180],[1,0,0,40],[0,1,0,50],[0,0,0,1]]",
    },
]
#: OpenAPI description of ``POST /v1/sessions/{id}/frames`` (Markdown, shown at ``/docs``).
FRAME_DESCRIPTION = """Fit one frame, warm-started from the session's last; answers its FramePose (NaN → null).
Three ways to send a frame:

* a point cloud as JSON: `{"points": [[x, y, z], ...], "frame": n}`, world mm, optionally
  `"T_world_thorax"` (4×4);
* a **raw cloud** (no JSON to encode or parse, for big clouds): `Content-Type:
  application/octet-stream`, the body N×3 little-endian float32 (or float64 with
  `X-Dtype: float64`), row-major, with the header `X-Shape: N,3`, the frame number as the
  query parameter `?frame=n` and optionally the torso pose as the header `X-T-World-Thorax`
  (JSON 4×4, mm);
* a frame-set of images turned into a cloud by stereo: multipart, one PNG/JPEG file per
  camera (field name = camera name) and the text field `frame`; or JSON
  `{"images": {camera: base64}, "frame": n}`.

`frame` is required and must increase: frames posted at the same time are fitted one after
another, in the order they get the session (422 without it, 409 for one not after the last).

A raw cloud from Python (numpy + httpx):

```python
pts = np.ascontiguousarray(cloud_mm, dtype="<f4")        # (N, 3) world mm
r = httpx.post(
    f"{url}/v1/sessions/{session_id}/frames?frame=7",
    content=pts.tobytes(),
    headers={
        "Content-Type": "application/octet-stream",
        "X-Shape": f"{len(pts)},3",
        "X-T-World-Thorax": json.dumps(T_world_thorax.tolist()),  # optional
    },
)
```
"""
OCTET_BODY = {
    "type": "string",
    "format": "binary",
    "description": "Raw little-endian floats, (N, 4) quaternions (w, x, y, z) or (N, 3, 3) "
    "matrices, row-major; headers X-Shape (e.g. '10000,4') and X-Dtype (float32 default, "
    "float64). Options as query parameters.",
}


#: The OpenAPI description of the service (``/docs``).
DESCRIPTION = """\
Joint-limit queries and stereo arm tracking over HTTP (armtrack).

Conventions: quaternions (w, x, y, z), real part first; rotation matrices act on column vectors;
positions in millimetres, world frame of tracker.cameras (Z up); angles in degrees in names
ending _deg. Non-finite numbers are null. Every error is {"detail": message}.

* `POST /v1/limits/check`, `POST /v1/limits/project`: batches of orientations, JSON or raw
  little-endian floats (application/octet-stream + X-Shape, X-Dtype).
* `POST /v1/sessions` → id; `POST /v1/sessions/{id}/frames` with a point cloud (JSON, or
  raw little-endian floats: application/octet-stream + X-Shape: N,3, ?frame=n and optionally
  X-T-World-Thorax) or a frame-set of images (multipart, one PNG/JPEG per camera, field name = camera name; or JSON
  base64) and its `frame` number (required, increasing: concurrent requests arrive in any
  order); `GET` / `DELETE /v1/sessions/{id}`.
"""
