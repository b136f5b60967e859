"""Calibrations of other tools: anipose ``calib.toml`` and EasyMocap ``intri.yml`` / ``extri.yml``.

Both formats store, per camera, the OpenCV pinhole model and the **world → camera** pose
(``p_cam = R p_world + t``, OpenCV camera frame: x right, y down, z forward). They are converted
once, here, into :class:`~armtrack.tracker.sensing.cameras.Camera` (``T_world_cam``: camera →
world, millimetres) and back.

* **anipose** (aniposelib ``CameraGroup.dump`` / ``load``): one TOML table per camera (``[cam_0]``,
  ``[cam_1]``, …, read in natural order of the table names) with ``name``, ``size = [w, h]``,
  ``matrix`` (3×3), ``distortions`` (up to 5: k1, k2, p1, p2, k3), ``rotation`` (Rodrigues vector)
  and ``translation``; an optional ``[metadata]`` table is ignored. The translation is in the unit
  of the calibration board, **millimetres by default** (``units=``).
* **EasyMocap** (OpenCV ``FileStorage`` YAML): ``names`` (list of camera names) and per camera
  ``K_<cam>`` (3×3), ``dist_<cam>`` (or ``D_<cam>``; 1×5), ``H_<cam>`` / ``W_<cam>`` (image size,
  optional: give ``image_size`` when absent) in ``intri.yml``; ``R_<cam>`` (3×1 Rodrigues vector)
  and/or ``Rot_<cam>`` (3×3) and ``T_<cam>`` (3×1) in ``extri.yml``. Translations are **metres by
  default** (``units=``).

Rotations must be proper (orthonormal to 1e-5, determinant +1); they are re-orthonormalised so the
values written with 6 decimals pass :class:`Camera`'s check. Neither format stores stereo pairs:
they are given as ``pairs`` (indices or names) or default to neighbours in file order taken as
stereo heads (``(0, 1), (2, 3), …``, as the rigs in ``configs/rigs``); each pair is ordered (left, right) by the cameras' positions (the right
camera's centre lies on the +x side of the left camera).

Example:
    >>> from armtrack.tracker.sensing.cameras import Camera, Rig
    >>> import tempfile, pathlib
    >>> rig = Rig((Camera.look_at("a", (200, 2000, 0), (0, 0, 0)),
    ...            Camera.look_at("b", (-200, 2000, 0), (0, 0, 0))), (("a", "b"),))
    >>> with tempfile.TemporaryDirectory() as d:
    ...     write_anipose(rig, pathlib.Path(d) / "calib.toml")
    ...     back = read_anipose(pathlib.Path(d) / "calib.toml")
    >>> back.names, back.pairs
    (('a', 'b'), (('a', 'b'),))
"""

from __future__ import annotations

import json
import logging
import re
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from armtrack.fileio import atomic_write
from armtrack.tracker.sensing.cameras import CalibrationError, Camera, Rig, read_calibration

__all__ = [
    "UNITS",
    "default_pairs",
    "parse_pairs",
    "read_anipose",
    "read_any",
    "read_easymocap",
    "write_anipose",
    "write_easymocap",
]

log = logging.getLogger(__name__)

#: Length units of a calibration file's translations, as millimetres per unit.
UNITS: dict[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0}

PairSpec = Sequence[tuple[int | str, int | str]]


def _scale(units: str) -> float:
    if units not in UNITS:
        raise CalibrationError(f"units: expected one of {sorted(UNITS)}, got {units!r}")
    return UNITS[units]


def _proper_rotation(R: np.ndarray, where: str, fix: str) -> np.ndarray:
    """``R`` (3, 3) checked to be a rotation (orthonormal to 1e-5, det +1) and re-orthonormalised."""
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if not err <= 1e-5 or not det > 0:
        kind = "a reflection (determinant -1)" if det < 0 and err <= 1e-5 else "not orthonormal"
        raise CalibrationError(
            f"{where}: the rotation is {kind} (|RᵀR − I| = {err:.2g}, det = {det:.4g}); {fix}"
        )
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def _dist5(d: np.ndarray, where: str) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64).reshape(-1)
    if d.size > 5 and np.any(d[5:]):
        raise CalibrationError(
            f"{where}: {d.size} distortion coefficients with non-zero k4…; only OpenCV's 5-coefficient "
            f"model (k1, k2, p1, p2, k3) is supported: recalibrate with that model"
        )
    return np.concatenate([d[:5], np.zeros(5)])[:5]


# ---- pairs ------------------------------------------------------------------------------------
def _oriented(a: Camera, b: Camera) -> tuple[str, str]:
    """``(left, right)``: the right camera's centre lies on the +x side of the left camera."""
    x_b_in_a = (a.T_cam_world @ np.append(b.center_mm, 1.0))[0]
    return (a.name, b.name) if x_b_in_a >= 0 else (b.name, a.name)


def default_pairs(cameras: Sequence[Camera]) -> tuple[tuple[str, str], ...]:
    """Neighbours in order as stereo heads, ``(0, 1), (2, 3), …`` (an odd last camera stays
    unpaired), each ordered (left, right) by position."""
    return tuple(_oriented(cameras[i], cameras[i + 1]) for i in range(0, len(cameras) - 1, 2))


def parse_pairs(text: str) -> list[tuple[int | str, int | str]]:
    """``"0-1,2-3"`` (indices) or ``"a:b,c:d"`` (names) → pair list; ``"none"`` → no pairs.

    Raises:
        CalibrationError: a token that is neither ``I-J`` nor ``NAME:NAME``.
    """
    if text.strip().lower() in ("", "none"):
        return []
    out: list[tuple[int | str, int | str]] = []
    for tok in text.split(","):
        tok = tok.strip()
        if m := re.fullmatch(r"(\d+)-(\d+)", tok):
            out.append((int(m[1]), int(m[2])))
        elif m := re.fullmatch(r"([^:\s]+):([^:\s]+)", tok):
            out.append((m[1], m[2]))
        else:
            raise CalibrationError(
                f"pairs: cannot read {tok!r}; write indices as 0-1,2-3 or names as left:right,…"
            )
    return out


def _rig(cams: list[Camera], pairs: PairSpec | None, source: str) -> Rig:
    names = [c.name for c in cams]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise CalibrationError(f"{source}: camera names {dup} appear more than once; rename them")
    if pairs is None:
        chosen = default_pairs(cams)
        log.info("%s: no stereo pairs in the file; pairing neighbours %s", source, chosen)
    else:
        by_name = {c.name: c for c in cams}

        def pick(x: int | str, p: tuple[Any, ...]) -> Camera:
            if isinstance(x, int | np.integer) and not isinstance(x, bool):
                if 0 <= x < len(cams):
                    return cams[int(x)]
                raise CalibrationError(
                    f"{source}: pair {p}: camera index {x} out of range 0…{len(cams) - 1}"
                )
            if x in by_name:
                return by_name[x]
            raise CalibrationError(f"{source}: pair {p}: unknown camera {x!r}; cameras are {names}")

        chosen = tuple(_oriented(pick(a, (a, b)), pick(b, (a, b))) for a, b in pairs)
        if any(a == b for a, b in chosen):
            raise CalibrationError(
                f"{source}: pairs {list(pairs)}: a pair needs two different cameras"
            )
    try:
        return Rig(tuple(cams), chosen)
    except ValueError as err:
        raise CalibrationError(f"{source}: {err}") from None


def _camera(source: str, name: Any, K, dist, R_cw, t_mm, size) -> Camera:  # type: ignore[no-untyped-def]
    T = np.eye(4)  # T_world_cam: the inverse of the file's world → camera (R_cw, t_mm)
    T[:3, :3], T[:3, 3] = R_cw.T, -R_cw.T @ t_mm
    try:
        return Camera(name, K, dist, T, int(size[0]), int(size[1]))
    except (ValueError, TypeError) as err:
        raise CalibrationError(f"{source}: camera {name!r}: {err}") from None


# ---- anipose ----------------------------------------------------------------------------------
def _natural_key(s: str) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def _array(value: Any, shape: tuple[int, ...], where: str, what: str) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64)
        got = f"shape {a.shape}" if a.shape != shape else "NaN/inf"
    except (TypeError, ValueError):
        a, got = None, "not a numeric array"
    if a is None or a.shape != shape or not np.isfinite(a).all():
        raise CalibrationError(
            f"{where}: {what}: expected finite numbers of shape {shape}, got {got}"
        )
    return a


_ANIPOSE_KEYS = ("name", "size", "matrix", "distortions", "rotation", "translation")


def read_anipose(path: str | Path, *, units: str = "mm", pairs: PairSpec | None = None) -> Rig:
    """Read an anipose / aniposelib ``calib.toml`` into a rig.

    Args:
        path: the TOML file.
        units: unit of the file's translations (``"mm"``, ``"cm"`` or ``"m"``): the unit the
            calibration board was measured in.
        pairs: stereo pairs by index or name; ``None``: neighbours in file order.

    Raises:
        CalibrationError: unreadable TOML, a camera table missing a key, a value of the wrong shape,
            a fisheye camera, an improper rotation, or unknown / duplicate names (naming the file,
            the camera and the fix).
    """
    path = Path(path)
    scale = _scale(units)
    try:
        doc = tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise CalibrationError(f"{path}: not a readable anipose calib.toml: {err}") from None
    keys = sorted((k for k in doc if k != "metadata"), key=_natural_key)
    if not keys:
        raise CalibrationError(f"{path}: no camera tables ([cam_0], [cam_1], …) in the file")
    cams = []
    for k in keys:
        t = doc[k]
        where = f"{path}: [{k}]"
        if not isinstance(t, dict):
            raise CalibrationError(f"{where}: expected a camera table, got {type(t).__name__}")
        missing = [f for f in _ANIPOSE_KEYS if f not in t]
        if missing:
            raise CalibrationError(f"{where}: missing {missing}; every camera table needs them")
        if t.get("fisheye"):
            raise CalibrationError(
                f"{where}: fisheye camera; only the pinhole model is supported: recalibrate without fisheye"
            )
        name = t["name"]
        if not isinstance(name, str):
            raise CalibrationError(f"{where}: name: expected a string, got {name!r}")
        where = f"{path}: camera {name!r} ([{k}])"
        size = _array(t["size"], (2,), where, "size [width, height]")
        if np.any(size != np.round(size)) or np.any(size <= 0):
            raise CalibrationError(f"{where}: size: expected positive integers, got {t['size']}")
        K = _array(t["matrix"], (3, 3), where, "matrix")
        d = t["distortions"]
        if not isinstance(d, list) or not 0 < len(d) <= 14:
            raise CalibrationError(
                f"{where}: distortions: expected a list of 1 to 14 numbers (k1, k2, p1, p2, k3), got {d!r}"
            )
        dist = _dist5(_array(d, (len(d),), where, "distortions"), where)
        rvec = _array(t["rotation"], (3,), where, "rotation (Rodrigues vector)")
        tvec = _array(t["translation"], (3,), where, "translation")
        R = cv2.Rodrigues(rvec.reshape(3, 1))[0]
        cams.append(_camera(str(path), name, K, dist, R, tvec * scale, size))
    return _rig(cams, pairs, str(path))


def write_anipose(rig: Rig, path: str | Path, *, units: str = "mm") -> None:
    """Write ``rig`` as an aniposelib ``calib.toml`` (tables ``[cam_<i>]`` in rig order; atomically).

    Pairs are not stored (the format has none). Translations are written in ``units``.
    """
    scale = _scale(units)
    lines = [f"# armtrack calibration: translations in {units}, world -> camera (aniposelib)"]
    for i, c in enumerate(rig.cameras):
        Tcw = c.T_cam_world
        rvec = cv2.Rodrigues(Tcw[:3, :3])[0].reshape(3)
        # repr: the shortest round-trip form, valid TOML for finite floats (Camera checks them)
        row = lambda v: "[ " + ", ".join(repr(float(x)) for x in v) + ",]"  # noqa: E731
        lines += [
            "",
            f"[cam_{i}]",
            f"name = {json.dumps(c.name)}",
            f"size = [ {c.width}, {c.height},]",
            "matrix = [ " + ", ".join(row(r) for r in c.K) + ",]",
            f"distortions = {row(c.dist)}",
            f"rotation = {row(rvec)}",
            f"translation = {row(Tcw[:3, 3] / scale)}",
        ]
    with atomic_write(path) as f:
        f.write("\n".join(lines) + "\n")


# ---- EasyMocap --------------------------------------------------------------------------------
class _Storage:
    """A read-only cv2.FileStorage with errors that name the file."""

    def __init__(self, path: Path) -> None:
        self.path = path
        if not path.is_file():
            raise CalibrationError(f"{path}: calibration file not found")
        try:
            self.fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except Exception as err:  # cv2.error, or SystemError from the bindings on parse errors
            cause = err.__cause__ or err
            raise CalibrationError(
                f"{path}: not a readable OpenCV FileStorage file: {str(cause).strip()[-200:]}"
            ) from None
        if not self.fs.isOpened():
            raise CalibrationError(f"{path}: could not be opened as an OpenCV FileStorage file")

    def has(self, key: str) -> bool:
        return not self.fs.getNode(key).empty()

    def names(self) -> list[str]:
        node = self.fs.getNode("names")
        if node.empty() or not node.isSeq():
            raise CalibrationError(
                f"{self.path}: key 'names' missing or not a list of camera names"
            )
        out = []
        for i in range(node.size()):
            n = node.at(i)
            out.append(str(int(n.real())) if n.isInt() else n.string())
        return out

    def mat(self, key: str, shapes: tuple[tuple[int, int], ...], cam: str) -> np.ndarray:
        where = f"{self.path}: camera {cam!r}: key {key!r}"
        node = self.fs.getNode(key)
        if node.empty():
            raise CalibrationError(f"{where} missing; add it or remove {cam!r} from 'names'")
        m = node.mat()
        want = " or ".join(f"{r}×{c}" for r, c in shapes)
        if m is None:
            raise CalibrationError(f"{where} is not an !!opencv-matrix (expected {want})")
        m = np.asarray(m, dtype=np.float64)
        if m.shape not in shapes:
            raise CalibrationError(f"{where} has shape {m.shape}, expected {want}")
        if not np.isfinite(m).all():
            raise CalibrationError(f"{where} holds NaN/inf; expected finite numbers")
        return m

    def integer(self, key: str) -> int | None:
        node = self.fs.getNode(key)
        if node.empty():
            return None
        if not node.isInt():
            raise CalibrationError(f"{self.path}: key {key!r} is not an integer (pixels)")
        return int(node.real())


def read_easymocap(
    intri: str | Path,
    extri: str | Path,
    *,
    units: str = "m",
    pairs: PairSpec | None = None,
    image_size: tuple[int, int] | None = None,
) -> Rig:
    """Read EasyMocap's ``intri.yml`` and ``extri.yml`` into a rig (cameras in ``intri``'s order).

    Args:
        intri, extri: the two OpenCV FileStorage YAML files.
        units: unit of ``T_<cam>`` (``"m"`` by default, as EasyMocap; ``"cm"``, ``"mm"``).
        pairs: stereo pairs by index or name; ``None``: neighbours in order.
        image_size: ``(width, height)`` for cameras without ``W_<cam>`` / ``H_<cam>``.

    Raises:
        CalibrationError: unreadable file, a camera missing from a file or a key, a matrix of the
            wrong shape, an improper rotation, ``R_`` and ``Rot_`` that disagree, or no image size.
    """
    scale = _scale(units)
    fi, fe = _Storage(Path(intri)), _Storage(Path(extri))
    try:
        names = fi.names()
        if not names:
            raise CalibrationError(f"{fi.path}: 'names' is empty; list the cameras")
        ext_names = fe.names() if fe.has("names") else names
        cams = []
        for n in names:
            if n not in ext_names:
                raise CalibrationError(
                    f"{fe.path}: camera {n!r} of {fi.path.name} is not in 'names'; "
                    f"add its R_{n}/T_{n} or drop it from {fi.path.name}"
                )
            K = fi.mat(f"K_{n}", ((3, 3),), n)
            dkey = f"dist_{n}" if fi.has(f"dist_{n}") or not fi.has(f"D_{n}") else f"D_{n}"
            dshapes = tuple((a, b) for k in (4, 5, 8) for a, b in ((1, k), (k, 1)))
            dist = _dist5(fi.mat(dkey, dshapes, n), f"{fi.path}: camera {n!r}")
            w, h = fi.integer(f"W_{n}"), fi.integer(f"H_{n}")
            if w is None or h is None:
                if image_size is None:
                    raise CalibrationError(
                        f"{fi.path}: camera {n!r}: no W_{n}/H_{n} (image size); add them or give "
                        f"the size (image_size=(w, h), --size WxH)"
                    )
                w, h = image_size
            where = f"{fe.path}: camera {n!r}"
            fix = f"write a rotation matrix (Rot_{n}) or Rodrigues vector (R_{n}) of a proper rotation"
            Rot = None
            if fe.has(f"Rot_{n}"):
                Rot = _proper_rotation(fe.mat(f"Rot_{n}", ((3, 3),), n), f"{where}: Rot_{n}", fix)
            if fe.has(f"R_{n}") or Rot is None:
                r = fe.mat(f"R_{n}", ((3, 1), (1, 3), (3, 3)), n)
                if r.shape == (3, 3):
                    R = _proper_rotation(r, f"{where}: R_{n}", fix)
                else:
                    R = cv2.Rodrigues(r.reshape(3, 1))[0]
                if Rot is not None and np.abs(R - Rot).max() > 1e-4:
                    raise CalibrationError(
                        f"{where}: R_{n} (Rodrigues) and Rot_{n} are different rotations "
                        f"(max difference {np.abs(R - Rot).max():.3g}); keep the right one only"
                    )
            else:
                R = Rot
            t = fe.mat(f"T_{n}", ((3, 1), (1, 3)), n).reshape(3)
            cams.append(_camera(str(fi.path), n, K, dist, R, t * scale, (w, h)))
    finally:
        fi.fs.release()
        fe.fs.release()
    return _rig(cams, pairs, f"{fi.path} + {fe.path.name}")


def _write_storage(path: Path, names: Sequence[str], fill) -> None:  # type: ignore[no-untyped-def]
    """An OpenCV FileStorage YAML: ``names`` (sequence), then what ``fill(fs)`` writes."""
    fs = cv2.FileStorage(".yml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    try:
        fs.startWriteStruct("names", cv2.FileNode_SEQ)
        for n in names:
            fs.write("", n)
        fs.endWriteStruct()
        fill(fs)
    except BaseException:
        fs.release()
        raise
    text = fs.releaseAndGetString()
    with atomic_write(path) as f:
        f.write(text)


def write_easymocap(rig: Rig, out_dir: str | Path, *, units: str = "m") -> tuple[Path, Path]:
    """Write ``rig`` as EasyMocap ``OUT_DIR/intri.yml`` and ``OUT_DIR/extri.yml`` (atomically).

    ``T_<cam>`` is written in ``units`` (metres by default). Pairs are not stored.

    Returns:
        ``(intri_path, extri_path)``.
    """
    scale = _scale(units)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    def intri(fs: Any) -> None:
        for c in rig.cameras:
            fs.write(f"K_{c.name}", c.K)
            fs.write(f"dist_{c.name}", c.dist.reshape(1, 5))
            fs.write(f"H_{c.name}", int(c.height))
            fs.write(f"W_{c.name}", int(c.width))

    def extri(fs: Any) -> None:
        for c in rig.cameras:
            Tcw = c.T_cam_world
            fs.write(f"R_{c.name}", cv2.Rodrigues(Tcw[:3, :3])[0])
            fs.write(f"Rot_{c.name}", Tcw[:3, :3])
            fs.write(f"T_{c.name}", (Tcw[:3, 3] / scale).reshape(3, 1))

    pi, pe = out / "intri.yml", out / "extri.yml"
    _write_storage(pi, rig.names, intri)
    _write_storage(pe, rig.names, extri)
    return pi, pe


# ---- any format -------------------------------------------------------------------------------
def read_any(
    paths: Sequence[str | Path],
    *,
    units: str | None = None,
    pairs: PairSpec | None = None,
    image_size: tuple[int, int] | None = None,
) -> Rig:
    """Read a calibration whatever its format, chosen by the file names.

    ``*.toml``: anipose; ``intri.yml`` + ``extri.yml`` (two files, or a folder holding them):
    EasyMocap; any other single YAML: armtrack's ``calibration.yaml``
    (:func:`~armtrack.tracker.sensing.cameras.read_calibration`; it stores its pairs and is in mm,
    so ``units`` must be ``None`` or ``"mm"``). ``units`` ``None`` means the format's default.

    Raises:
        CalibrationError: a combination of files that is none of these, or any reader's error.
    """
    ps = [Path(p) for p in paths]
    if len(ps) == 1 and ps[0].is_dir():
        ps = [ps[0] / "intri.yml", ps[0] / "extri.yml"]
    if len(ps) == 1 and ps[0].suffix == ".toml":
        return read_anipose(ps[0], units=units or "mm", pairs=pairs)
    by_stem = {p.stem: p for p in ps}
    if len(ps) == 2 and set(by_stem) == {"intri", "extri"}:
        em = (by_stem["intri"], by_stem["extri"])
        return read_easymocap(*em, units=units or "m", pairs=pairs, image_size=image_size)
    if len(ps) == 1 and ps[0].suffix in (".yaml", ".yml"):
        if units not in (None, "mm"):
            raise CalibrationError(
                f"{ps[0]}: armtrack calibrations are in mm; drop units {units!r}"
            )
        rig = read_calibration(ps[0])
        return rig if pairs is None else _rig(list(rig.cameras), pairs, str(ps[0]))
    raise CalibrationError(
        f"{[str(p) for p in ps]}: not a known calibration; give calib.toml (anipose), intri.yml and "
        f"extri.yml or their folder (EasyMocap), or an armtrack calibration.yaml"
    )
