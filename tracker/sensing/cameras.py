"""Calibrated pinhole cameras, multi-camera rigs and their calibration files.

Conventions (written once, used by every module of ``tracker``):

* **Units**: millimetres for every length (positions, translations, depths); pixels in images.
* **Camera frame** (OpenCV): x right, y down, z forward along the optical axis. A camera sees
  points with ``z > 0``. Pixel ``(u, v)`` has its origin at the centre of the top-left pixel,
  u to the right, v down (OpenCV's convention; ``cx = (width - 1) / 2`` is the image centre).
* **Poses**: ``T_world_cam`` is the 4×4 rigid transform taking camera coordinates to world
  coordinates, acting on column vectors: ``p_world = T_world_cam @ [p_cam; 1]``. Its inverse,
  world → camera, is what OpenCV calls ``(R, t)`` (``p_cam = R p_world + t``); calibration files
  store that (``R_<cam>``, ``T_<cam>``) so OpenCV tools read them unchanged.
* **World frame** of the synthetic scenes: right-handed, **Z up**; the subject faces **+Y**, so
  the subject's right is **+X**; the origin is near the right shoulder joint centre (about 1.4 m
  above the floor, which is the plane ``z = -1400``). The cameras stand in front of the subject
  (positive Y), about 2 m away.
* **Distortion**: OpenCV's 5-coefficient model ``(k1, k2, p1, p2, k3)``.

Example:
    >>> cam = Camera.look_at("c", eye_mm=(0, 2000, 0), target_mm=(0, 0, 0), fx=500.0,
    ...                      width=160, height=120)
    >>> uv, depth = cam.project(np.array([0.0, 0.0, 0.0]))
    >>> uv.round(3).tolist(), float(depth)
    ([79.5, 59.5], 2000.0)
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any, overload

import cv2
import numpy as np
import torch
from pydantic.dataclasses import dataclass as pydantic_dataclass

from armtrack.config import STRICT_FINITE, ConfigError, load_config
from armtrack.errors import InputError
from armtrack.fileio import atomic_write

__all__ = [
    "CalibrationError",
    "Camera",
    "CameraConfig",
    "Rig",
    "RigConfig",
    "load_rig",
    "look_at_pose",
    "read_calibration",
    "rig_from_config",
    "write_calibration",
]

log = logging.getLogger(__name__)


class CalibrationError(InputError):
    """A calibration file that cannot be used; the message names the file and the key."""


def _as_matrix(x: object, name: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"{name}: expected an array of numbers with shape {shape}, got {type(x).__name__} ({err})"
        ) from None
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: expected finite values, got NaN/inf")
    a.setflags(write=False)
    return a


def look_at_pose(
    eye_mm: Sequence[float], target_mm: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """``T_world_cam`` (4, 4) of a camera at ``eye_mm`` whose optical axis passes through ``target_mm``.

    The camera's x axis is horizontal (perpendicular to ``up``), its y axis points "down" (against
    ``up``), z forward.

    Raises:
        ValueError: eye and target coincide, or the viewing direction is parallel to ``up``.
    """
    eye = np.asarray(eye_mm, dtype=np.float64).reshape(3)
    tgt = np.asarray(target_mm, dtype=np.float64).reshape(3)
    upv = np.asarray(up, dtype=np.float64).reshape(3)
    f = tgt - eye
    if np.linalg.norm(f) < 1e-9:
        raise ValueError(f"look_at: eye {eye.tolist()} and target coincide; give distinct points")
    f /= np.linalg.norm(f)
    x = np.cross(f, upv)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError(
            f"look_at: viewing direction {f.tolist()} is parallel to up {upv.tolist()}; choose another up"
        )
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, f], axis=1)
    T[:3, 3] = eye
    return T


@dataclasses.dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera (OpenCV pinhole model with 5 distortion coefficients).

    Attributes:
        name: camera name, unique within a rig.
        K: (3, 3) intrinsic matrix in pixels.
        dist: (5,) distortion coefficients (k1, k2, p1, p2, k3).
        T_world_cam: (4, 4) camera → world rigid transform, translation in mm.
        width, height: image size in pixels.
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    T_world_cam: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or any(c.isspace() for c in self.name):
            raise ValueError(
                f"Camera name: expected a non-empty string without spaces, got {self.name!r}"
            )
        K = _as_matrix(self.K, f"camera {self.name!r} K", (3, 3))
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9 or K[1, 0] or K[2, 0] or K[2, 1]:
            raise ValueError(
                f"camera {self.name!r} K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}"
            )
        dist = (
            np.zeros(5)
            if self.dist is None
            else np.asarray(self.dist, dtype=np.float64).reshape(-1)
        )
        dist = _as_matrix(dist, f"camera {self.name!r} dist", (5,))
        T = _as_matrix(self.T_world_cam, f"camera {self.name!r} T_world_cam", (4, 4))
        R = T[:3, :3]
        if (
            np.abs(R.T @ R - np.eye(3)).max() > 1e-6
            or np.linalg.det(R) < 0
            or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9
        ):
            raise ValueError(
                f"camera {self.name!r} T_world_cam: expected a rigid transform (rotation + translation, last row 0 0 0 1)"
            )
        for attr in ("width", "height"):
            v = getattr(self, attr)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v <= 0:
                raise ValueError(f"camera {self.name!r} {attr}: expected a positive int, got {v!r}")
            object.__setattr__(self, attr, int(v))
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "T_world_cam", T)

    # ---- constructors ---------------------------------------------------------------------
    @classmethod
    def look_at(
        cls,
        name: str,
        eye_mm: Sequence[float],
        target_mm: Sequence[float],
        up: Sequence[float] = (0.0, 0.0, 1.0),
        fx: float = 700.0,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        width: int = 640,
        height: int = 480,
        dist: Sequence[float] | None = None,
    ) -> Camera:
        """A camera at ``eye_mm`` looking at ``target_mm``; ``cx, cy`` default to the image centre."""
        K = np.array(
            [
                [fx, 0.0, (width - 1) / 2 if cx is None else cx],
                [0.0, fx if fy is None else fy, (height - 1) / 2 if cy is None else cy],
                [0.0, 0.0, 1.0],
            ]
        )
        return cls(
            name,
            K,
            np.zeros(5) if dist is None else np.asarray(dist, float),
            look_at_pose(eye_mm, target_mm, up),
            width,
            height,
        )

    # ---- derived quantities ---------------------------------------------------------------
    @property
    def T_cam_world(self) -> np.ndarray:
        """(4, 4) world → camera transform (OpenCV's ``[R | t]``)."""
        R = self.T_world_cam[:3, :3]
        T = np.eye(4)
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ self.T_world_cam[:3, 3]
        return T

    @property
    def center_mm(self) -> np.ndarray:
        """(3,) optical centre in world mm."""
        return self.T_world_cam[:3, 3].copy()

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels, as OpenCV functions expect."""
        return (self.width, self.height)

    # ---- projection -----------------------------------------------------------------------
    @overload
    def project(self, points_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...
    @overload
    def project(
        self, points_world: np.ndarray | Sequence[Any]
    ) -> tuple[np.ndarray, np.ndarray]: ...

    def project(self, points_world):  # type: ignore[no-untyped-def]
        """Project world points into the (distorted) image.

        Uses kornia's OpenCV-compatible distortion model; torch inputs keep their dtype and
        device (and gradients), numpy inputs return float64 numpy arrays.

        Args:
            points_world: ``(..., 3)`` world points in mm.

        Returns:
            ``(uv, depth_mm)``: ``uv (..., 2)`` pixel coordinates, ``depth_mm (...)`` the z-depth
            along the optical axis (≤ 0 for points behind the camera, whose ``uv`` is meaningless).
        """
        from kornia.geometry.calibration import distort_points

        from armtrack.checks import as_float_tensor, check_last_dims, flatten_batch

        is_torch = isinstance(points_world, torch.Tensor)
        p = as_float_tensor(
            points_world if is_torch else np.asarray(points_world, dtype=np.float64), "points_world"
        )
        check_last_dims(p, "points_world", (3,), "world points in mm")
        flat, _ = flatten_batch(p, 1)
        T = torch.tensor(self.T_cam_world, dtype=p.dtype, device=p.device)
        pc = flat @ T[:3, :3].T + T[:3, 3]
        z = pc[:, 2]
        zs = torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z)
        xn = pc[:, :2] / zs[:, None]
        K = torch.tensor(self.K, dtype=p.dtype, device=p.device)
        uv_ideal = xn @ K[:2, :2].T + K[:2, 2]
        if np.any(self.dist):
            dist = torch.tensor(self.dist, dtype=p.dtype, device=p.device)
            uv = distort_points(uv_ideal, K, dist) if flat.shape[0] else uv_ideal
        else:
            uv = uv_ideal
        batch = tuple(p.shape[:-1])
        uv, depth = uv.reshape(*batch, 2), z.reshape(batch)
        if is_torch:
            return uv, depth
        return uv.numpy(), depth.numpy()

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel viewing rays in world coordinates, for ray casting.

        The ray of pixel ``(u, v)`` (pixel centres) passes through the point that projects to that
        pixel *with* the camera's distortion (the pixel grid is undistorted iteratively), so a
        rendered image has the lens distortion of the camera.

        Returns:
            ``(origins, directions)``, each ``(height, width, 3)`` float32 in world mm. Directions
            are **not** unit vectors: their camera-frame z component is 1, so a hit at ray parameter
            ``t`` lies at z-depth ``t`` mm.
        """
        xn = _undistorted_grid(self.K.tobytes(), self.dist.tobytes(), self.width, self.height)
        d_cam = np.concatenate([xn, np.ones((*xn.shape[:2], 1))], axis=-1)
        R = self.T_world_cam[:3, :3]
        d = (d_cam @ R.T).astype(np.float32)
        o = np.broadcast_to(self.T_world_cam[:3, 3].astype(np.float32), d.shape).copy()
        return o, d

    def __repr__(self) -> str:
        c = self.center_mm
        return f"Camera({self.name!r}, {self.width}x{self.height}, fx={self.K[0, 0]:.1f}, centre_mm=({c[0]:.0f}, {c[1]:.0f}, {c[2]:.0f}))"


_GRID_CACHE: dict[tuple[bytes, bytes, int, int], np.ndarray] = {}


def _undistorted_grid(Kb: bytes, db: bytes, width: int, height: int) -> np.ndarray:
    """(H, W, 2) normalised (z = 1) coordinates of every pixel centre, lens distortion removed."""
    key = (Kb, db, width, height)
    if key not in _GRID_CACHE:
        K = np.frombuffer(Kb, dtype=np.float64).reshape(3, 3)
        dist = np.frombuffer(db, dtype=np.float64)
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        uv = np.stack([u, v], -1).reshape(-1, 1, 2)
        if np.any(dist):
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
            xn = cv2.undistortPoints(uv, K, dist, None, None, None, crit).reshape(height, width, 2)
        else:
            xn = ((uv.reshape(-1, 2) - K[:2, 2]) @ np.linalg.inv(K[:2, :2]).T).reshape(
                height, width, 2
            )
        if len(_GRID_CACHE) > 32:
            _GRID_CACHE.clear()
        _GRID_CACHE[key] = xn
    return _GRID_CACHE[key]


@dataclasses.dataclass(frozen=True, eq=False)
class Rig:
    """Calibrated cameras and the stereo pairs formed from them.

    Attributes:
        cameras: the cameras, names unique.
        pairs: stereo pairs as ``(left, right)`` camera names; the left camera is the one whose
            image shows the scene shifted right (positive disparity), i.e. it sits on the negative
            x side of its partner.
    """

    cameras: tuple[Camera, ...]
    pairs: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        cams = tuple(self.cameras)
        names = [c.name for c in cams]
        if not cams:
            raise ValueError("Rig: expected at least one camera, got none")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"Rig: camera names must be unique, got duplicates {dup}")
        pairs = tuple((str(a), str(b)) for a, b in self.pairs)
        for a, b in pairs:
            for n in (a, b):
                if n not in names:
                    raise ValueError(
                        f"Rig pair ({a}, {b}): unknown camera {n!r}; cameras are {names}"
                    )
            if a == b:
                raise ValueError(f"Rig pair ({a}, {b}): a stereo pair needs two different cameras")
        object.__setattr__(self, "cameras", cams)
        object.__setattr__(self, "pairs", pairs)

    @property
    def names(self) -> tuple[str, ...]:
        """Camera names in rig order."""
        return tuple(c.name for c in self.cameras)

    def __getitem__(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera named {name!r} in the rig; cameras are {list(self.names)}")

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(self.cameras)

    def __len__(self) -> int:
        return len(self.cameras)


# ---- rig configs (YAML) -----------------------------------------------------------------------
@pydantic_dataclass(config=STRICT_FINITE)
class CameraConfig:
    """One camera of a rig config. Give the pose either as ``eye_mm``/``target_mm``/``up`` or as ``T_world_cam``."""

    name: str
    """Camera name (unique, no spaces)."""
    fx: float
    """Focal length along x, pixels."""
    fy: float | None = None
    """Focal length along y, pixels (defaults to ``fx``)."""
    cx: float | None = None
    """Principal point x, pixels (defaults to ``(width - 1) / 2``)."""
    cy: float | None = None
    """Principal point y, pixels (defaults to ``(height - 1) / 2``)."""
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    """OpenCV distortion ``(k1, k2, p1, p2, k3)``."""
    resolution: tuple[int, int] = (640, 480)
    """Image size ``(width, height)`` in pixels."""
    eye_mm: tuple[float, float, float] | None = None
    """Optical centre in world mm (with ``target_mm``)."""
    target_mm: tuple[float, float, float] | None = None
    """A world point (mm) on the optical axis."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """World "up" direction; the image's y axis points against it."""
    T_world_cam: list[list[float]] | None = None
    """Explicit 4×4 camera → world transform (mm), instead of eye/target/up."""


@pydantic_dataclass(config=STRICT_FINITE)
class RigConfig:
    """A rig: cameras and stereo pairs."""

    cameras: list[CameraConfig]
    """The cameras."""
    pairs: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    """Stereo pairs ``[left, right]`` by camera name."""


def rig_from_config(cfg: RigConfig, source: str = "rig config") -> Rig:
    """Build a :class:`Rig` from a validated :class:`RigConfig`.

    Raises:
        ConfigError: a camera with both or neither pose forms, or an invalid camera.
    """
    cams = []
    for i, c in enumerate(cfg.cameras):
        w, h = c.resolution
        where = f"{source}: cameras[{i}] ({c.name!r})"
        try:
            if c.T_world_cam is not None:
                if c.eye_mm is not None or c.target_mm is not None:
                    raise ValueError("give either T_world_cam or eye_mm/target_mm, not both")
                T = np.asarray(c.T_world_cam, dtype=np.float64)
            elif c.eye_mm is not None and c.target_mm is not None:
                T = look_at_pose(c.eye_mm, c.target_mm, c.up)
            else:
                raise ValueError(
                    "missing pose: give eye_mm and target_mm (and optionally up), or T_world_cam"
                )
            K = np.array(
                [
                    [c.fx, 0.0, (w - 1) / 2 if c.cx is None else c.cx],
                    [0.0, c.fx if c.fy is None else c.fy, (h - 1) / 2 if c.cy is None else c.cy],
                    [0.0, 0.0, 1.0],
                ]
            )
            cams.append(Camera(c.name, K, np.asarray(c.distortion), T, w, h))
        except (ValueError, TypeError) as err:
            raise ConfigError(f"{where}: {err}") from None
    try:
        return Rig(tuple(cams), tuple(tuple(p) for p in cfg.pairs))  # type: ignore[arg-type]
    except ValueError as err:
        raise ConfigError(f"{source}: {err}") from None


def load_rig(path: str | Path) -> Rig:
    """Load a rig from a YAML rig config (``configs/rigs/*.yaml``), strictly.

    Raises:
        ConfigError: file missing, invalid YAML, unknown keys, bad values (naming file and key).
    """
    cfg = load_config(RigConfig, Path(path))
    return rig_from_config(cfg, str(path))


# ---- calibration files (cv2.FileStorage YAML) ---------------------------------------------------
def write_calibration(rig: Rig, path: str | Path) -> None:
    """Write the rig's calibration as an OpenCV ``FileStorage`` YAML file (atomically).

    Layout (EasyMocap-like, one file): ``names`` (sequence of camera names), ``pairs`` (sequence
    of ``[left, right]``), ``units`` (``"mm"``) and per camera ``K_<cam>`` (3×3), ``dist_<cam>``
    (1×5), ``R_<cam>`` (3×1 Rodrigues vector), ``Rot_<cam>`` (3×3), ``T_<cam>`` (3×1, mm) with
    ``p_cam = Rot p_world + T`` (world → camera, as OpenCV expects), ``width_<cam>``,
    ``height_<cam>`` (pixels).
    """
    fs = cv2.FileStorage(".yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    try:
        fs.startWriteStruct("names", cv2.FileNode_SEQ)
        for n in rig.names:
            fs.write("", n)
        fs.endWriteStruct()
        fs.startWriteStruct("pairs", cv2.FileNode_SEQ)
        for a, b in rig.pairs:
            fs.startWriteStruct("", cv2.FileNode_SEQ)
            fs.write("", a)
            fs.write("", b)
            fs.endWriteStruct()
        fs.endWriteStruct()
        fs.write("units", "mm")
        for c in rig.cameras:
            Tcw = c.T_cam_world
            fs.write(f"K_{c.name}", c.K)
            fs.write(f"dist_{c.name}", c.dist.reshape(1, 5))
            fs.write(f"R_{c.name}", cv2.Rodrigues(Tcw[:3, :3])[0])
            fs.write(f"Rot_{c.name}", Tcw[:3, :3])
            fs.write(f"T_{c.name}", Tcw[:3, 3].reshape(3, 1))
            fs.write(f"width_{c.name}", int(c.width))
            fs.write(f"height_{c.name}", int(c.height))
    except BaseException:
        fs.release()
        raise
    text = fs.releaseAndGetString()
    with atomic_write(path) as f:
        f.write(text)


def _node_strings(node: Any) -> list[Any]:
    out = []
    for i in range(node.size()):
        n = node.at(i)
        out.append(_node_strings(n) if n.isSeq() else n.string())
    return out


def read_calibration(path: str | Path) -> Rig:
    """Read a calibration written by :func:`write_calibration` (or an EasyMocap-like file in mm).

    ``R_<cam>`` may be a 3×1 Rodrigues vector or a 3×3 matrix; ``Rot_<cam>`` (3×3) wins when both
    are present. ``pairs`` is optional.

    Raises:
        CalibrationError: file missing or unreadable, a missing key or a matrix of the wrong shape
            (the message names the file and the key).
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except Exception as err:  # cv2.error, or SystemError from the bindings on parse errors
        cause = err.__cause__ or err
        raise CalibrationError(
            f"{path}: not a readable OpenCV FileStorage file: {str(cause).strip()[-200:]}"
        ) from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: could not be opened as an OpenCV FileStorage file")
    try:
        names_node = fs.getNode("names")
        if names_node.empty() or not names_node.isSeq():
            raise CalibrationError(f"{path}: key 'names' missing or not a sequence of camera names")
        names = _node_strings(names_node)

        def mat(key: str, shapes: tuple[tuple[int, int], ...]) -> np.ndarray:
            node = fs.getNode(key)
            if node.empty():
                raise CalibrationError(f"{path}: key {key!r} missing")
            try:
                m = node.mat()
            except cv2.error:
                m = None
            if m is None:
                raise CalibrationError(
                    f"{path}: key {key!r} is not a matrix (expected shape {' or '.join(map(str, shapes))})"
                )
            m = np.asarray(m, dtype=np.float64)
            if m.shape not in shapes:
                raise CalibrationError(
                    f"{path}: key {key!r} has shape {m.shape}, expected {' or '.join(map(str, shapes))}"
                )
            return m

        def integer(key: str) -> int:
            node = fs.getNode(key)
            if node.empty() or not node.isInt():
                raise CalibrationError(
                    f"{path}: key {key!r} missing or not an integer (image size in pixels)"
                )
            return int(node.real())

        units = fs.getNode("units")
        if not units.empty() and units.string() != "mm":
            raise CalibrationError(
                f"{path}: key 'units' is {units.string()!r}; only 'mm' is supported"
            )
        cams = []
        for n in names:
            K = mat(f"K_{n}", ((3, 3),))
            dist = mat(f"dist_{n}", ((1, 5), (5, 1), (1, 4), (4, 1)))
            dist = np.concatenate([dist.reshape(-1), np.zeros(5)])[:5]
            if not fs.getNode(f"Rot_{n}").empty():
                R = mat(f"Rot_{n}", ((3, 3),))
            else:
                R = mat(f"R_{n}", ((3, 1), (1, 3), (3, 3)))
                if R.shape != (3, 3):
                    R = cv2.Rodrigues(R.reshape(3, 1))[0]
            t = mat(f"T_{n}", ((3, 1), (1, 3))).reshape(3)
            T = np.eye(4)
            T[:3, :3] = R.T
            T[:3, 3] = -R.T @ t
            try:
                cams.append(Camera(n, K, dist, T, integer(f"width_{n}"), integer(f"height_{n}")))
            except ValueError as err:
                raise CalibrationError(f"{path}: camera {n!r}: {err}") from None
        pairs_node = fs.getNode("pairs")
        pairs = [] if pairs_node.empty() else _node_strings(pairs_node)
        if any(not isinstance(p, list) or len(p) != 2 for p in pairs):
            raise CalibrationError(
                f"{path}: key 'pairs' must be a sequence of [left, right] name pairs, got {pairs}"
            )
        try:
            return Rig(tuple(cams), tuple((a, b) for a, b in pairs))
        except ValueError as err:
            raise CalibrationError(f"{path}: {err}") from None
    except UnicodeDecodeError as err:  # a string node's bytes (names, units)
        raise CalibrationError(
            f"{path}: not UTF-8 text ({err.reason}); save the calibration as UTF-8"
        ) from None
    finally:
        fs.release()
