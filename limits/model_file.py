"""Model files: a :class:`armtrack.limits.model.JointLimitModel` as JSON, and back.

A model file is one JSON object: ``format`` (:data:`FORMAT`), ``schema_version``
(:data:`SCHEMA_VERSION`), joint, side, reference frame, the frame convention, units, fit method,
the chart, the primitives, the boundary scale, the fit report, the provenance, and optionally
``"clamp_samples"``: the chart coordinates of the training samples near the boundary that
``project(method="samples")`` needs, rows ``[x, y, z]`` in the model's chart (``rotvec``: the
rotation vector of ``q_c⁻¹ ⊗ q`` in radians; ``vector``: its quaternion vector part), rounded to
``10**-CLAMP_DECIMALS``. Files without the key load and project with ``"gradient"``.

Every problem with a file is a :class:`ModelFileError` (a ``ValueError``) whose message names the
file, what is wrong and what to do.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from armtrack.errors import InputError
from armtrack.fileio import atomic_write
from armtrack.limits.chart import Chart
from armtrack.limits.clamp import read_clamp_samples
from armtrack.limits.field import BlobField

if TYPE_CHECKING:
    from armtrack.limits.model import JointLimitModel

__all__ = [
    "CLAMP_DECIMALS",
    "FORMAT",
    "FRAME_CONVENTION",
    "FRAME_CONVENTIONS",
    "SCHEMA_VERSION",
    "ModelFileError",
    "model_arguments",
    "model_to_dict",
    "read_model_json",
    "write_model",
]

SCHEMA_VERSION = 1
FORMAT = "armtrack.limits/joint-limit-model"
FRAME_CONVENTION = (
    "quaternion (w, x, y, z), real part first; rotation of the shoulder frame (columns: a1 upper arm "
    "shoulder->elbow, a2 = normal of the shoulder-elbow-wrist plane (elbow hinge axis), a3 = a1 x a2) "
    "in the reference frame; ISB thorax: X forward, Y up, Z right; left arms mirrored to the right"
)
#: The frame convention per joint, written into each model file.
FRAME_CONVENTIONS = {
    "shoulder": FRAME_CONVENTION,
    "hip": "quaternion (w, x, y, z), real part first; rotation of the thigh frame (ISB femur axes: "
    "y knee->hip centre, z = normal of the hip-knee-ankle plane (knee hinge axis, right), x = y x z "
    "forward) in the reference frame; ISB pelvis (Wu 2002): X forward, Y up, Z right; skeleton: Z "
    "left->right hip centre, Y towards the root; left hips mirrored to the right",
}
CLAMP_DECIMALS = 6  # clamp samples are stored rounded to 1e-6 chart units (radians for rotvec)
_POINTS_SLOT = "@@armtrack-clamp-sample-rows@@"  # placeholder that write_model() fills with rows


class ModelFileError(InputError):
    """A model file that cannot be used (corrupt, truncated, unknown version, wrong side)."""


def _tensor_list(t: torch.Tensor) -> list[Any]:
    return t.detach().cpu().to(torch.float64).tolist()


def model_to_dict(model: JointLimitModel) -> dict[str, Any]:
    """The model as JSON-friendly data (schema version :data:`SCHEMA_VERSION`)."""
    return {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "joint": model.joint,
        "side": model.side,
        "reference": model.reference,
        "frame_convention": FRAME_CONVENTIONS.get(model.joint, FRAME_CONVENTION),
        "units": {
            "chart": "radians (rotvec) or sin(angle/2) (vector)",
            "distance": "degrees",
            "penalty": "radians squared",
        },
        "method": model.method,
        "chart": model.chart.to_dict(),
        "field": {
            "kind": "blobby spherical primitives",
            "function": "f_i(x) = exp(k * (1 - |x - c_i|^2 / e_i^2)); f = sum_i f_i; valid where f >= iso",
            "stickiness": model.blobs.stickiness,
            "iso": model.blobs.iso,
            "centres": _tensor_list(model.blobs.centres),
            "radii": _tensor_list(model.blobs.radii),
        },
        "boundary_scale_per_rad": model.boundary_scale,
        "project_margin_deg": model.project_margin_deg,
        "fit_report": model.fit_report,
        "provenance": model.provenance,
        **(
            {}
            if model.clamp_samples is None
            else {
                "clamp_samples": {
                    "description": "training samples near the boundary, for "
                    "project(method='samples'): chart coordinates [x, y, z] in the model's "
                    "chart (rotvec: rotation vector of q_c^-1 * q, radians; vector: its "
                    "quaternion vector part)",
                    "decimals": CLAMP_DECIMALS,
                    "points": _tensor_list(model.clamp_samples),
                }
            }
        ),
    }


def write_model(d: Mapping[str, Any], path: str | Path) -> None:
    """Write :func:`model_to_dict` data as JSON, atomically (a temporary file renamed into place).

    Indented one level per key, except the clamp samples: one ``[x, y, z]`` row per line, which
    keeps the file small and readable.
    """
    d = dict(d)
    rows: list[Any] = []
    if "clamp_samples" in d:
        rows = d["clamp_samples"]["points"]
        d["clamp_samples"] = {**d["clamp_samples"], "points": _POINTS_SLOT}
    with atomic_write(path) as f:
        text = json.dumps(d, indent=1, default=_json_default)
        if rows:
            body = ",\n   ".join(json.dumps(r) for r in rows)
            text = text.replace(json.dumps(_POINTS_SLOT), f"[\n   {body}\n  ]", 1)
        f.write(text)
        f.write("\n")


def _check_header(d: object, source: str) -> Mapping[str, Any]:
    """Refuse data that is not a model of this schema version, naming what came instead."""
    if not isinstance(d, Mapping):
        raise ModelFileError(
            f"{source}: not an armtrack joint-limit model (expected a JSON object with format "
            f"{FORMAT!r}, got a JSON {type(d).__name__}); fit one with `armtrack limits fit`"
        )
    if "format" not in d:
        raise ModelFileError(
            f"{source}: not an armtrack joint-limit model (missing format; expected {FORMAT!r}); "
            f"fit one with `armtrack limits fit`"
        )
    if d["format"] != FORMAT:
        raise ModelFileError(
            f"{source}: not an armtrack joint-limit model (format: expected {FORMAT!r}, got "
            f"{d['format']!r}); fit one with `armtrack limits fit`"
        )
    ver = d.get("schema_version")
    if ver != SCHEMA_VERSION:
        raise ModelFileError(
            f"{source}: model schema version {ver!r} is not supported (this armtrack reads version "
            f"{SCHEMA_VERSION}); refit the model with `armtrack limits fit` or upgrade armtrack"
        )
    return d


def model_arguments(d: object, source: str = "model") -> dict[str, Any]:
    """The :class:`~armtrack.limits.model.JointLimitModel` constructor's arguments from
    :func:`model_to_dict` data (``field`` and ``chart`` positional first, then keywords).

    Raises:
        ModelFileError: not a model, another schema version, or a missing or invalid entry.
    """
    d = _check_header(d, source)
    try:
        fd, cd = d["field"], d["chart"]
        centres = torch.tensor(fd["centres"], dtype=torch.float64)
        radii = torch.tensor(fd["radii"], dtype=torch.float64)
        centre = torch.tensor(cd["centre_wxyz"], dtype=torch.float64)
        blobs = BlobField(
            centres.reshape(-1, 3) if centres.numel() else centres,
            radii,
            float(fd["stickiness"]),
            float(fd["iso"]),
        )
        if centre.shape != (4,) or abs(float(centre.norm()) - 1) > 1e-6:
            raise ValueError("chart centre must be a unit quaternion (w, x, y, z)")
        chart = Chart(cd["kind"], centre)
        side = d["side"]
        if side not in ("right", "left"):
            raise ValueError(f"side must be 'right' or 'left', got {side!r}")
        joint = str(d.get("joint", "shoulder"))
        if joint not in FRAME_CONVENTIONS:
            raise ValueError(f"joint must be one of {', '.join(FRAME_CONVENTIONS)}, got {joint!r}")
        return {
            "field": blobs,
            "chart": chart,
            "side": side,
            "reference": str(d["reference"]),
            "method": str(d.get("method", "unknown")),
            "boundary_scale": float(d["boundary_scale_per_rad"]),
            "project_margin_deg": float(d.get("project_margin_deg", 2.0)),
            "joint": joint,
            "fit_report": d.get("fit_report", {}),
            "provenance": d.get("provenance", {}),
            "clamp_samples": read_clamp_samples(d.get("clamp_samples")),
        }
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        what = f"missing key {err}" if isinstance(err, KeyError) else str(err)
        raise ModelFileError(
            f"{source}: corrupt model file ({what}); refit it with `armtrack limits fit`"
        ) from None


def read_model_json(path: str | Path) -> Any:
    """The parsed JSON of a model file (not yet checked as a model).

    Raises:
        ModelFileError: the file is missing, or is not valid JSON (truncated or corrupt).
    """
    p = Path(path)
    if not p.is_file():
        raise ModelFileError(f"{p}: model file not found; fit one with `armtrack limits fit`")
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ModelFileError(
            f"{p}: not valid JSON ({err}); the file is truncated or corrupt — refit it"
        ) from None


def _json_default(o: object) -> object:
    if isinstance(o, torch.Tensor):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
