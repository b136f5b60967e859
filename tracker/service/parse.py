"""Request parsing for the tracking service: bodies → validated numpy arrays, or a clear 4xx.

Every function raises :class:`ServiceError` (an HTTP status and a message naming the field, what
was expected, what came and what to do) and nothing else for bad input. Big arrays go through
:func:`orjson.loads` and :func:`numpy.asarray`, not pydantic (why: :mod:`armtrack.tracker.service`).
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import orjson

__all__ = [
    "UNIT_TOLERANCE",
    "ServiceError",
    "as_array",
    "as_orientations",
    "as_points",
    "as_points_array",
    "as_transform",
    "decode_base64",
    "decode_image",
    "loads_object",
    "parse_octet_stream",
]

#: Largest accepted deviation of a quaternion's norm from 1 (or of ``RᵀR`` from ``I`` for a
#: matrix); inputs within it are re-normalised (JSON often carries rounded values), inputs beyond
#: it are refused with 422.
UNIT_TOLERANCE = 1e-3


class ServiceError(Exception):
    """A request the service cannot answer: HTTP ``status`` and a message naming the problem."""

    def __init__(self, status: int, message: str, headers: Mapping[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = int(status)
        self.message = message
        self.headers = dict(headers or {})


def loads_object(body: bytes, what: str = "request body") -> dict[str, Any]:
    """Parse a JSON object body.

    Raises:
        ServiceError: 400 for an empty body, invalid UTF-8 or JSON (with line and column), 422
            when the top level is not an object.
    """
    if not body.strip():
        raise ServiceError(400, f"{what}: empty; expected a JSON object")
    try:
        data = orjson.loads(body)
    except orjson.JSONDecodeError:
        # strict JSON failed: the standard library also reads NaN / Infinity (then rejected with
        # a 422 naming the row) and words its errors for people
        try:
            data = json.loads(body)
        except UnicodeDecodeError as err:
            raise ServiceError(400, f"{what}: not UTF-8 text ({err.reason})") from None
        except json.JSONDecodeError as err:
            raise ServiceError(
                400,
                f"{what}: malformed JSON at line {err.lineno}, column {err.colno}: {err.msg}",
            ) from None
    if not isinstance(data, dict):
        raise ServiceError(
            422, f"{what}: expected a JSON object at the top level, got {type(data).__name__}"
        )
    return data


def as_array(value: object, name: str, tail: tuple[int, ...], meaning: str) -> np.ndarray:
    """A float64 array of shape ``(N, *tail)`` from nested lists (``[]`` gives ``(0, *tail)``).

    Raises:
        ServiceError: 422 for ragged lists, non-numbers, NaN/inf or the wrong shape.
    """
    if isinstance(value, list) and not value:
        return np.zeros((0, *tail))
    try:
        a = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError):
        raise ServiceError(
            422,
            f"{name}: expected a list of {meaning} (numbers, shape (N, {', '.join(map(str, tail))}))"
            f", got ragged lists or non-numbers",
        ) from None
    if a.ndim != 1 + len(tail) or tuple(a.shape[1:]) != tail:
        want = ", ".join(map(str, tail))
        raise ServiceError(
            422, f"{name}: expected shape (N, {want}) ({meaning}), got {tuple(a.shape)}"
        )
    _check_finite(a, name)
    return a


def _check_finite(a: np.ndarray, name: str) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ServiceError(
            422,
            f"{name}: expected finite numbers, got NaN/inf (first at index {list(idx)}); "
            "drop or fill missing values before sending",
        )


def as_orientations(a: np.ndarray, name: str) -> np.ndarray:
    """Validated unit quaternions ``(N, 4)`` (w, x, y, z), float64, from ``(N, 4)`` quaternions or
    ``(N, 3, 3)`` rotation matrices.

    Quaternions within :data:`UNIT_TOLERANCE` of unit norm are normalised; matrices within it of
    orthonormal (and with determinant +1) are converted with
    :func:`armtrack.limits.rotations.matrix_to_quaternion` and normalised.

    Raises:
        ServiceError: 422 naming the first offending row and its norm / orthonormality error.

    Example:
        >>> as_orientations(np.array([[1.0, 0.0, 0.0, 0.0005]]), "q").round(6).tolist()
        [[1.0, 0.0, 0.0, 0.0005]]
        >>> as_orientations(np.eye(3)[None], "R").tolist()
        [[1.0, 0.0, 0.0, 0.0]]
        >>> as_orientations(np.array([[2.0, 0.0, 0.0, 0.0]]), "q")
        Traceback (most recent call last):
        ...
        armtrack.tracker.service.parse.ServiceError: q: expected unit quaternions (w, x, y, z) (norm within 0.001 of 1), got norm 2 at row 0; normalise them before sending
    """
    _check_finite(a, name)
    if a.ndim == 2 and a.shape[1] == 4:
        norm = np.linalg.norm(a, axis=1)
        off = np.abs(norm - 1.0)
        if off.size and float(off.max()) > UNIT_TOLERANCE:
            i = int(off.argmax())
            raise ServiceError(
                422,
                f"{name}: expected unit quaternions (w, x, y, z) (norm within {UNIT_TOLERANCE} "
                f"of 1), got norm {norm[i]:.6g} at row {i}; normalise them before sending",
            )
        return a / norm[:, None] if a.size else a
    if a.ndim == 3 and a.shape[1:] == (3, 3):
        import torch

        from armtrack.limits.rotations import matrix_to_quaternion

        if not len(a):
            return np.zeros((0, 4))
        ortho = np.abs(np.einsum("nji,njk->nik", a, a) - np.eye(3)).max(axis=(1, 2))
        if float(ortho.max()) > UNIT_TOLERANCE:
            i = int(ortho.argmax())
            raise ServiceError(
                422,
                f"{name}: expected rotation matrices (|RᵀR − I| within {UNIT_TOLERANCE}), got "
                f"{ortho[i]:.3g} at row {i}; re-orthonormalise them (e.g. via an SVD) first",
            )
        det = np.linalg.det(a)
        if float(det.min()) < 0:
            i = int(det.argmin())
            raise ServiceError(
                422,
                f"{name}: expected proper rotations (det = +1), got a reflection at row {i}; "
                "mirror a left arm into the right-arm convention first",
            )
        q = matrix_to_quaternion(torch.from_numpy(np.ascontiguousarray(a))).numpy()
        return q / np.linalg.norm(q, axis=1, keepdims=True)
    raise ServiceError(
        422,
        f"{name}: expected quaternions (N, 4) (w, x, y, z) or rotation matrices (N, 3, 3), "
        f"got shape {tuple(a.shape)}",
    )


def as_points(value: object, name: str = "points") -> np.ndarray:
    """A point cloud ``(N, 3)`` float64 in world millimetres (``N`` may be 0).

    Raises:
        ServiceError: 422 for a wrong shape, non-numbers or NaN/inf.
    """
    return as_array(value, name, (3,), "[x, y, z] points in world mm")


def as_points_array(a: np.ndarray, name: str = "body") -> np.ndarray:
    """A decoded raw cloud (:func:`parse_octet_stream`) checked as ``(N, 3)`` finite world mm.

    Raises:
        ServiceError: 422 for another shape or NaN/inf.
    """
    if a.ndim != 2 or a.shape[1] != 3:
        raise ServiceError(
            422, f"{name}: expected X-Shape N,3 ([x, y, z] points in world mm), got {a.shape}"
        )
    _check_finite(a, name)
    return a


def as_transform(value: object, name: str) -> np.ndarray:
    """A rigid transform ``(4, 4)`` float64 (rotation block orthonormal, translation in mm).

    Raises:
        ServiceError: 422 for a wrong shape, NaN, a non-rotation block or a last row that is not
            ``[0, 0, 0, 1]``.
    """
    try:
        T = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError):
        raise ServiceError(
            422, f"{name}: expected a 4×4 matrix of numbers (rigid transform, mm)"
        ) from None
    if T.shape != (4, 4):
        raise ServiceError(
            422, f"{name}: expected shape (4, 4) (rigid transform, mm), got {T.shape}"
        )
    _check_finite(T, name)
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > UNIT_TOLERANCE or np.linalg.det(R) < 0:
        raise ServiceError(
            422,
            f"{name}: the upper-left 3×3 block must be a rotation (|RᵀR − I| = {err:.3g}, "
            f"det = {np.linalg.det(R):.3g}); send a rigid transform thorax → world in mm",
        )
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ServiceError(422, f"{name}: the last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


def parse_octet_stream(body: bytes, headers: Mapping[str, str]) -> np.ndarray:
    """A raw little-endian float array body → float64 array of the shape in ``X-Shape``.

    Headers: ``X-Shape`` (required, e.g. ``10000,4`` or ``10000,3,3``), ``X-Dtype``
    (``float32``, the default, or ``float64``).

    Raises:
        ServiceError: 400 for a missing / malformed header, 422 when the byte count does not
            match the shape.

    Example:
        >>> body = np.array([[1, 0, 0, 0]], "<f4").tobytes()
        >>> parse_octet_stream(body, {"x-shape": "1,4"}).tolist()
        [[1.0, 0.0, 0.0, 0.0]]
    """
    raw_shape = headers.get("x-shape")
    if raw_shape is None:
        raise ServiceError(
            400,
            "application/octet-stream body: header X-Shape missing; send e.g. 'X-Shape: 10000,4' "
            "(quaternions) or 'X-Shape: 10000,3,3' (rotation matrices)",
        )
    try:
        shape = tuple(int(s) for s in raw_shape.replace("x", ",").split(",") if s.strip())
    except ValueError:
        raise ServiceError(
            400, f"header X-Shape: expected integers separated by commas, got {raw_shape!r}"
        ) from None
    if not shape or any(s < 0 for s in shape):
        raise ServiceError(400, f"header X-Shape: expected non-negative sizes, got {raw_shape!r}")
    dtype_name = headers.get("x-dtype", "float32").strip().lower()
    if dtype_name not in ("float32", "float64"):
        raise ServiceError(400, f"header X-Dtype: expected float32 or float64, got {dtype_name!r}")
    dtype = np.dtype("<f4" if dtype_name == "float32" else "<f8")
    n = math.prod(shape)
    if len(body) != n * dtype.itemsize:
        raise ServiceError(
            422,
            f"application/octet-stream body: X-Shape {shape} of {dtype_name} needs "
            f"{n * dtype.itemsize} bytes, got {len(body)}",
        )
    return np.frombuffer(body, dtype=dtype).reshape(shape).astype(np.float64)


def decode_base64(text: object, name: str) -> bytes:
    """Bytes of a base64 string (standard alphabet, padding optional).

    Raises:
        ServiceError: 422 when ``text`` is not a string of valid base64.
    """
    if not isinstance(text, str):
        raise ServiceError(
            422, f"{name}: expected a base64 string (PNG or JPEG file), got {type(text).__name__}"
        )
    try:
        return base64.b64decode(text + "=" * (-len(text) % 4), validate=True)
    except (binascii.Error, ValueError):
        raise ServiceError(422, f"{name}: not valid base64 text") from None


def decode_image(data: bytes, name: str, size: tuple[int, int]) -> np.ndarray:
    """Decode a PNG / JPEG file's bytes into an ``(H, W, 3)`` uint8 RGB image of ``size`` (W, H).

    Raises:
        ServiceError: 422 when the bytes are not a decodable image or the size differs from the
            calibration's.
    """
    import cv2

    if not data:
        raise ServiceError(422, f"{name}: empty image file")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ServiceError(
            422, f"{name}: not a decodable image ({len(data)} bytes); send PNG or JPEG files"
        )
    if (img.shape[1], img.shape[0]) != tuple(size):
        raise ServiceError(
            422,
            f"{name}: image is {img.shape[1]}x{img.shape[0]} pixels, but the session's "
            f"calibration says {size[0]}x{size[1]} for this camera",
        )
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
