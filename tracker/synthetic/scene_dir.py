"""The folder a rendered scene lives in, and the one place that reads and writes it.

Layout (a contract: the stereo and tracking code read it)::

    DIR/scene.yaml                        the resolved scene config (renders the same images again)
    DIR/calibration.yaml                  the rig, tracker.cameras.write_calibration (OpenCV YAML)
    DIR/images/<camera>/<frame:06d>.png   8-bit RGB colour images
    DIR/depth/<camera>/<frame:06d>.png    16-bit depth, 0.1 mm units along the optical axis (z),
                                          0 = no surface (also depths beyond 6553.5 mm)
    DIR/labels/<camera>/<frame:06d>.png   8-bit part ids (0 background, 1 torso, 2 upper arm,
                                          3 forearm, 4 hand)
    DIR/truth.json                        ground truth per frame (see below)

``truth.json`` holds ``format``, ``version``, ``units``, ``conventions`` (quaternion order, the
frames involved, axes), ``fps`` and ``frames``: a list sorted by frame, each with ``frame``,
``time_s``, ``shoulder_quaternion_wxyz`` (the shoulder rotation in the ISB thorax frame, as
:func:`armtrack.limits.frames_from_markers` returns it), ``elbow_flexion_deg``, ``swing_twist_deg``,
``shoulder_mm``, ``elbow_mm``, ``wrist_mm``, ``hand_mm`` (world) and ``T_world_thorax`` (4×4).

Every file is written atomically (a temporary file renamed into place), so a frame whose files
all exist is complete. Reading errors (a missing or unreadable file) are :class:`SceneDirError`
naming the path.

Example:
    >>> import tempfile
    >>> d = SceneDir(tempfile.mkdtemp())
    >>> d.image_path("cam0", 7).relative_to(d.root).as_posix()
    'images/cam0/000007.png'
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from armtrack.errors import InputError
from armtrack.fileio import atomic_write
from armtrack.tracker.sensing.cameras import CalibrationError, Rig, read_calibration

__all__ = [
    "DEPTH_SCALE_PER_MM",
    "TRUTH_FORMAT",
    "SceneDir",
    "SceneDirError",
    "SceneTruth",
    "decode_depth",
    "encode_depth",
]

log = logging.getLogger(__name__)

#: Depth PNG units per millimetre (0.1 mm steps).
DEPTH_SCALE_PER_MM = 10.0
TRUTH_FORMAT = "armtrack-scene-truth"
TRUTH_VERSION = 1

CONVENTIONS = {
    "quaternion": "(w, x, y, z), real part first; q and -q are the same rotation",
    "shoulder_quaternion_wxyz": (
        "rotation of the upper-arm frame in the ISB thorax frame (columns a1 along the upper arm, "
        "a2 the elbow hinge axis, a3 = a1 x a2), as limits.frames_from_markers returns it"
    ),
    "elbow_flexion_deg": "forearm direction R (cos b, 0, -sin b); 0 straight, negative bent backwards",
    "swing_twist_deg": "tracker.motion: elevation from hanging (-Y), plane atan2(d.X, d.Z), twist about the humerus",
    "thorax_frame": "ISB: origin IJ, X forward, Y up, Z right",
    "world_frame": "mm, Z up, the subject faces +Y, its right is +X (tracker.cameras)",
    "T_world_thorax": "4x4 thorax -> world, column vectors, mm",
    "depth_png": "uint16, 0.1 mm units along the optical axis, 0 = no surface",
    "labels_png": "uint8 part ids: 0 background, 1 torso, 2 upper arm, 3 forearm, 4 hand",
}


class SceneDirError(InputError):
    """A scene folder's file that is missing, unreadable or malformed; the message names the path."""


def encode_depth(depth_mm: np.ndarray) -> np.ndarray:
    """``(H, W)`` float depth in mm (0 = none) → uint16 in 0.1 mm (0 = none or beyond range)."""
    d = np.asarray(depth_mm, dtype=np.float64) * DEPTH_SCALE_PER_MM
    ok = np.isfinite(d) & (d > 0) & (d <= np.iinfo(np.uint16).max)
    return np.where(ok, np.rint(np.where(ok, d, 0)), 0).astype(np.uint16)


def decode_depth(depth_png: np.ndarray) -> np.ndarray:
    """uint16 depth in 0.1 mm → ``(H, W)`` float32 mm (0 = no surface)."""
    return (np.asarray(depth_png, dtype=np.float32) / np.float32(DEPTH_SCALE_PER_MM)).astype(
        np.float32
    )


@dataclass(frozen=True)
class SceneTruth:
    """Ground truth of a rendered scene, one row per frame in ``truth.json`` (sorted by frame).

    Attributes:
        frames: ``(F,)`` int64 frame indices.
        shoulder_q: ``(F, 4)`` float64 quaternions (w, x, y, z), ISB thorax frame.
        elbow_flexion_deg: ``(F,)`` float64.
        shoulder_mm, elbow_mm, wrist_mm, hand_mm: ``(F, 3)`` float64, world mm.
        T_world_thorax: ``(F, 4, 4)`` float64.
        records: the raw per-frame records.
        meta: everything else in the file (format, units, conventions, fps …; ``body`` holds the
            body sizes of an upper-body scene).
        pronation_deg: ``(F,)`` right forearm pronation (upper-body scenes; else ``None``).
        left: the left arm of an upper-body scene (else ``None``): ``shoulder_q`` ``(F, 4)``
            (right-arm convention, mirrored), ``elbow_flexion_deg``, ``pronation_deg`` ``(F,)``,
            ``shoulder_mm``, ``elbow_mm``, ``wrist_mm``, ``hand_mm`` ``(F, 3)``.
    """

    frames: np.ndarray
    shoulder_q: np.ndarray
    elbow_flexion_deg: np.ndarray
    shoulder_mm: np.ndarray
    elbow_mm: np.ndarray
    wrist_mm: np.ndarray
    hand_mm: np.ndarray
    T_world_thorax: np.ndarray
    records: list[dict[str, Any]]
    meta: dict[str, Any]
    pronation_deg: np.ndarray | None = None
    left: dict[str, np.ndarray] | None = None

    def index(self, frame: int) -> int:
        """Row of ``frame``; ``KeyError`` if the frame has no truth."""
        hit = np.flatnonzero(self.frames == frame)
        if hit.size == 0:
            raise KeyError(
                f"frame {frame} has no ground truth (frames {self.frames.min(initial=0)}…{self.frames.max(initial=-1)})"
            )
        return int(hit[0])


class SceneDir:
    """A rendered scene's folder: paths, atomic frame writes and readers.

    Args:
        root: the folder (created on the first write).
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"SceneDir({str(self.root)!r})"

    # ---- paths ----------------------------------------------------------------------------
    @property
    def scene_yaml(self) -> Path:
        return self.root / "scene.yaml"

    @property
    def calibration_yaml(self) -> Path:
        return self.root / "calibration.yaml"

    @property
    def truth_json(self) -> Path:
        return self.root / "truth.json"

    def image_path(self, camera: str, frame: int) -> Path:
        return self.root / "images" / camera / f"{int(frame):06d}.png"

    def depth_path(self, camera: str, frame: int) -> Path:
        return self.root / "depth" / camera / f"{int(frame):06d}.png"

    def label_path(self, camera: str, frame: int) -> Path:
        return self.root / "labels" / camera / f"{int(frame):06d}.png"

    # ---- calibration ----------------------------------------------------------------------
    def rig(self) -> Rig:
        """The cameras from ``calibration.yaml``.

        Raises:
            SceneDirError: the file is missing or unreadable.
        """
        try:
            return read_calibration(self.calibration_yaml)
        except CalibrationError as err:
            raise SceneDirError(str(err)) from None

    def cameras(self) -> tuple[str, ...]:
        """Camera names, from ``calibration.yaml``."""
        return self.rig().names

    def frames(self, camera: str | None = None) -> list[int]:
        """Frames with an image of ``camera`` (default: the first camera), sorted."""
        cam = camera or self.cameras()[0]
        folder = self.root / "images" / cam
        if not folder.is_dir():
            return []
        return sorted(int(p.stem) for p in folder.glob("[0-9]" * 6 + ".png"))

    # ---- writing --------------------------------------------------------------------------
    def write_frame(
        self,
        frame: int,
        views: Mapping[str, Any],
        *,
        depth: bool = True,
        labels: bool = True,
        png_compression: int = 3,
    ) -> None:
        """Write one frame's images (and depth, labels) of every camera in ``views``, atomically.

        Args:
            frame: the frame index.
            views: camera name → :class:`armtrack.tracker.synthetic.render.View` (``rgb`` (H, W, 3) uint8 RGB,
                ``depth_mm`` (H, W) float32 mm, ``part_id`` (H, W) uint8).
            depth: write the depth PNGs.
            labels: write the label PNGs.
            png_compression: PNG compression level 0–9.
        """
        if not 0 <= png_compression <= 9:
            raise ValueError(f"png_compression: expected 0–9, got {png_compression}")
        params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
        for cam, v in views.items():
            rgb = np.asarray(v.rgb)
            if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
                raise ValueError(
                    f"views[{cam!r}].rgb: expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}"
                )
            self._write_png(
                self.image_path(cam, frame), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params
            )
            if depth:
                self._write_png(self.depth_path(cam, frame), encode_depth(v.depth_mm), params)
            if labels:
                self._write_png(
                    self.label_path(cam, frame), np.asarray(v.part_id, dtype=np.uint8), params
                )

    @staticmethod
    def _write_png(path: Path, image: np.ndarray, params: list[int]) -> None:
        ok, buf = cv2.imencode(".png", image, params)
        if not ok:
            raise SceneDirError(
                f"{path}: PNG encoding failed for an image of shape {image.shape} {image.dtype}"
            )
        with atomic_write(path, "wb") as f:
            f.write(buf.tobytes())

    def is_frame_done(
        self,
        frame: int,
        cameras: Sequence[str] | None = None,
        *,
        depth: bool = True,
        labels: bool = True,
    ) -> bool:
        """Whether every file of ``frame`` exists for every camera (default: the calibration's)."""
        cams = self.cameras() if cameras is None else cameras
        for cam in cams:
            paths = [self.image_path(cam, frame)]
            paths += [self.depth_path(cam, frame)] if depth else []
            paths += [self.label_path(cam, frame)] if labels else []
            if not all(p.is_file() for p in paths):
                return False
        return True

    def write_truth(
        self,
        records: Sequence[Mapping[str, Any]],
        *,
        fps: float,
        merge: bool = True,
        scene_fingerprint: str = "",
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        """Write ``truth.json`` atomically, merged with the frames already there (new ones win).

        ``scene_fingerprint`` (:meth:`armtrack.tracker.synthetic.scene.Scene.fingerprint`) records which scene the
        frames belong to, so that a later render can tell stale frames from finished ones.
        ``extra`` adds (or replaces) top-level entries, e.g. an upper-body scene's ``body``.
        """
        by_frame: dict[int, Mapping[str, Any]] = {}
        if merge and self.truth_json.is_file():
            try:
                by_frame = {int(r["frame"]): r for r in self._read_truth_json()["frames"]}
            except SceneDirError as err:
                log.warning("replacing unreadable %s (%s)", self.truth_json, err)
        for r in records:
            by_frame[int(r["frame"])] = r
        doc = {
            "format": TRUTH_FORMAT,
            "version": TRUTH_VERSION,
            "units": {"length": "mm", "angle": "deg", "time": "s"},
            "conventions": CONVENTIONS,
            "fps": fps,
            "scene_fingerprint": scene_fingerprint,
            **(dict(extra) if extra else {}),
            "frames": [by_frame[k] for k in sorted(by_frame)],
        }
        with atomic_write(self.truth_json) as f:
            json.dump(doc, f, indent=1)
            f.write("\n")

    # ---- reading --------------------------------------------------------------------------
    def _read_png(self, path: Path, flags: int) -> np.ndarray:
        if not path.is_file():
            raise SceneDirError(
                f"{path}: file not found; render the scene first (armtrack render SCENE.yaml -o {self.root})"
            )
        img = cv2.imread(str(path), flags)
        if img is None:
            raise SceneDirError(f"{path}: not a readable PNG image")
        return img

    def _cams(self, cameras: Sequence[str] | None) -> Sequence[str]:
        return self.cameras() if cameras is None else cameras

    def read_images(
        self, frame: int, cameras: Sequence[str] | None = None
    ) -> dict[str, np.ndarray]:
        """camera → ``(H, W, 3)`` uint8 **RGB** image of ``frame``."""
        out = {}
        for cam in self._cams(cameras):
            p = self.image_path(cam, frame)
            img = self._read_png(p, cv2.IMREAD_COLOR)
            out[cam] = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        return out

    def read_depth(self, frame: int, cameras: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """camera → ``(H, W)`` float32 depth in mm along the optical axis (0 = no surface)."""
        out = {}
        for cam in self._cams(cameras):
            p = self.depth_path(cam, frame)
            d = self._read_png(p, cv2.IMREAD_UNCHANGED)
            if d.dtype != np.uint16 or d.ndim != 2:
                raise SceneDirError(
                    f"{p}: expected a 16-bit single-channel PNG, got {d.dtype} with shape {d.shape}"
                )
            out[cam] = decode_depth(d)
        return out

    def read_labels(
        self, frame: int, cameras: Sequence[str] | None = None
    ) -> dict[str, np.ndarray]:
        """camera → ``(H, W)`` uint8 part ids."""
        out = {}
        for cam in self._cams(cameras):
            p = self.label_path(cam, frame)
            lab = self._read_png(p, cv2.IMREAD_UNCHANGED)
            if lab.dtype != np.uint8 or lab.ndim != 2:
                raise SceneDirError(
                    f"{p}: expected an 8-bit single-channel PNG, got {lab.dtype} with shape {lab.shape}"
                )
            out[cam] = lab
        return out

    def _read_truth_json(self) -> dict[str, Any]:
        p = self.truth_json
        if not p.is_file():
            raise SceneDirError(
                f"{p}: file not found; render the scene first (armtrack render SCENE.yaml -o {self.root})"
            )
        try:
            doc = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise SceneDirError(f"{p}: not readable JSON ({err})") from None
        if (
            not isinstance(doc, dict)
            or doc.get("format") != TRUTH_FORMAT
            or not isinstance(doc.get("frames"), list)
        ):
            raise SceneDirError(
                f"{p}: not an armtrack truth file (expected format {TRUTH_FORMAT!r} and a 'frames' list)"
            )
        return doc

    def truth_fingerprint(self) -> str | None:
        """The ``scene_fingerprint`` recorded in ``truth.json`` (``None``: no readable file)."""
        try:
            return str(self._read_truth_json().get("scene_fingerprint", ""))
        except SceneDirError:
            return None

    def has_frames(self) -> bool:
        """Whether any image has been written (under ``images/``)."""
        folder = self.root / "images"
        return folder.is_dir() and any(folder.glob("*/[0-9]*.png"))

    def read_truth(self) -> SceneTruth:
        """The ground truth of every rendered frame.

        Raises:
            SceneDirError: ``truth.json`` missing, unreadable, or with a malformed record.
        """
        doc = self._read_truth_json()
        recs = doc["frames"]
        try:
            arrays = {
                "frames": np.array([int(r["frame"]) for r in recs], dtype=np.int64),
                "shoulder_q": np.array(
                    [r["shoulder_quaternion_wxyz"] for r in recs], dtype=np.float64
                ).reshape(-1, 4),
                "elbow_flexion_deg": np.array(
                    [r["elbow_flexion_deg"] for r in recs], dtype=np.float64
                ),
                **{
                    k: np.array([r[k] for r in recs], dtype=np.float64).reshape(-1, 3)
                    for k in ("shoulder_mm", "elbow_mm", "wrist_mm", "hand_mm")
                },
                "T_world_thorax": np.array(
                    [r["T_world_thorax"] for r in recs], dtype=np.float64
                ).reshape(-1, 4, 4),
            }
            upper = bool(recs) and all("left_arm" in r for r in recs)
            if upper:
                arrays["pronation_deg"] = np.array(
                    [r["pronation_deg"] for r in recs], dtype=np.float64
                )
                la = [r["left_arm"] for r in recs]
                arrays["left"] = {
                    "shoulder_q": np.array(
                        [a["shoulder_quaternion_wxyz"] for a in la], dtype=np.float64
                    ).reshape(-1, 4),
                    **{
                        k: np.array([a[k] for a in la], dtype=np.float64)
                        for k in ("elbow_flexion_deg", "pronation_deg")
                    },
                    **{
                        k: np.array([a[k] for a in la], dtype=np.float64).reshape(-1, 3)
                        for k in ("shoulder_mm", "elbow_mm", "wrist_mm", "hand_mm")
                    },
                }
        except (KeyError, TypeError, ValueError) as err:
            raise SceneDirError(
                f"{self.truth_json}: malformed frame record ({type(err).__name__}: {err})"
            ) from None
        meta = {k: v for k, v in doc.items() if k != "frames"}
        return SceneTruth(**arrays, records=recs, meta=meta)
