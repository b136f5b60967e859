"""The smallest inputs of the bugs the fuzz tests found, one test each (tests/fuzz/test_fuzz_readers.py).

Each input made a reader raise another exception than its documented InputError (a
UnicodeDecodeError, OverflowError, cv2.error or plain ValueError), return infinite positions or
rates, or (C3D) allocate gigabytes for tens of seconds.
"""

from __future__ import annotations

import functools
import json
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import ezc3d
import numpy as np
import pytest
import torch
from fuzz_support import check_read

from armtrack.config import ConfigError
from armtrack.errors import InputError
from armtrack.limits import JointLimitModel
from armtrack.limits.io import read_markers
from armtrack.limits.io.bvh import read_bvh_points
from armtrack.limits.io.c3d import read_c3d_points
from armtrack.limits.io.common import MarkerFileError
from armtrack.limits.io.csv_markers import read_markers_csv
from armtrack.limits.io.markerset import load_markerset
from armtrack.limits.io.poses import read_poses
from armtrack.limits.io.trc import read_trc_points
from armtrack.limits.model_file import ModelFileError
from armtrack.tracker.experiments.experiment import load_experiment
from armtrack.tracker.sensing.cameras import CalibrationError, load_rig, read_calibration
from armtrack.tracker.synthetic.scene import load_scene
from armtrack.tracker.synthetic.scene_dir import SceneDir, SceneDirError
from armtrack.tracker.synthetic.upper_scene import load_upper_scene


@pytest.fixture
def folder() -> Iterator[Path]:
    with tempfile.TemporaryDirectory() as d:
        yield Path(d)


def _raises(
    folder: Path, name: str, data: bytes, read: Callable[[Path], object], error: type
) -> str:
    """Write ``data`` as ``name``; ``read`` must raise ``error`` naming the file; its message."""
    p = folder / name
    p.write_bytes(data)
    with pytest.raises(error) as info:
        check_read(read, p, ())
    assert p.name in str(info.value)
    return str(info.value)


# ---- non-UTF-8 text: UnicodeDecodeError --------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "read", "error"),
    [
        ("markers.csv", read_markers_csv, MarkerFileError),
        ("poses.csv", read_poses, MarkerFileError),
        ("set.yaml", load_markerset, MarkerFileError),
        ("scene.yaml", load_scene, ConfigError),
        ("upper.yaml", load_upper_scene, ConfigError),
        ("rig.yaml", load_rig, ConfigError),
        ("experiment.yaml", load_experiment, ConfigError),
    ],
    ids=["csv", "poses", "markerset", "scene", "upper_scene", "rig", "experiment"],
)
def test_non_utf8_is_an_input_error(folder: Path, name: str, read: Callable, error: type) -> None:
    assert "UTF-8" in _raises(folder, name, b"\x80", read, error)


def test_poses_non_utf8_after_the_first_chunk(folder: Path) -> None:
    """The header decodes, the bytes past the first 8 KiB do not (a second read of the file)."""
    data = b"frame,w,x,y,z\n" + b"1,1,0,0,0\n" * 1000 + b"\x80\n"
    assert "UTF-8" in _raises(folder, "poses.csv", data, read_poses, MarkerFileError)


# ---- numbers past int64 / float range: OverflowError, infinite values --------------------------------
_TRC_HEAD = (
    "PathFileType\t4\t(X/Y/Z)\tf.trc\n"
    "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\n"
    "{rate}\t{rate}\t{frames}\t1\t{units}\n"
    "Frame#\tTime\tGH\t\t\n"
    "\t\tX1\tY1\tZ1\n\n"
)


def _trc(rows: str, *, rate: str = "60", frames: str = "1", units: str = "mm") -> bytes:
    return (_TRC_HEAD.format(rate=rate, frames=frames, units=units) + rows).encode()


@pytest.mark.parametrize(
    "data",
    [
        _trc("1\t0\tinf\n"),  # an infinite cell
        _trc("1e300\t0\t1\t2\t3\n"),  # a frame number past int64
        _trc("1\t0\t1e306\t0\t0\n", units="m"),  # finite in m, infinite in mm
    ],
    ids=["inf-cell", "huge-frame", "overflow-in-mm"],
)
def test_trc_bad_numbers(folder: Path, data: bytes) -> None:
    _raises(folder, "f.trc", data, read_trc_points, MarkerFileError)


def test_trc_non_finite_header_counts_and_rates(folder: Path) -> None:
    """NumFrames 'inf' raised OverflowError; a DataRate of 'nan' or 0 came back as the rate."""
    p = folder / "f.trc"
    for rate in ("nan", "0", "-60", "inf"):
        p.write_bytes(_trc("1\t0\t1\t2\t3\n", rate=rate, frames="inf"))
        out = check_read(read_trc_points, p)
        assert out is not None and out.rate_hz is None, rate


@pytest.mark.parametrize(
    ("data", "units"),
    [
        (b"frame,a_x,a_y,a_z\n1e300,1,2,3\n", "mm"),
        (b"frame,a_x,a_y,a_z\n1,1e306,2,3\n", "m"),
    ],
    ids=["huge-frame", "overflow-in-mm"],
)
def test_marker_csv_bad_numbers(folder: Path, data: bytes, units: str) -> None:
    _raises(folder, "m.csv", data, lambda p: read_markers(p, units=units), MarkerFileError)


def test_poses_huge_frame_number(folder: Path) -> None:
    _raises(folder, "poses.csv", b"frame,w,x,y,z\n1e300,1,0,0,0\n", read_poses, MarkerFileError)


_BVH = (
    "HIERARCHY\nROOT Hips\n{{\nOFFSET {offset} 0 0\nCHANNELS 3 Xposition Yposition Zposition\n"
    "End Site\n{{\nOFFSET 0 1 0\n}}\n}}\nMOTION\nFrames: {frames}\nFrame Time: {ft}\n{values}\n"
)


@pytest.mark.parametrize(
    "fields",
    [
        {"ft": "nan"},  # round(nan): a plain ValueError
        {"ft": "1e-320"},  # 1 / frame_time overflows: OverflowError
        {"values": "inf 0 0"},  # infinite positions returned
        {"offset": "inf"},
        {"offset": "1e308", "values": "1e308 0 0"},  # finite numbers, infinite sum
    ],
    ids=["nan-frame-time", "tiny-frame-time", "inf-motion", "inf-offset", "overflow"],
)
def test_bvh_bad_numbers(folder: Path, fields: dict[str, str]) -> None:
    text = _BVH.format(**{"offset": "0", "frames": "1", "ft": "0.01", "values": "0 0 0", **fields})
    _raises(folder, "m.bvh", text.encode(), read_bvh_points, MarkerFileError)


# ---- C3D ----------------------------------------------------------------------------------------------
def _c3d(folder: Path, *, inf_point: bool = False) -> Path:
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = np.array([100.0])
    c["parameters"]["POINT"]["LABELS"]["value"] = ("a", "b")
    pts = np.zeros((4, 2, 3))
    pts[3] = 1
    if inf_point:
        pts[0, 0, 1] = np.inf
    c["data"]["points"] = pts
    p = folder / "t.c3d"
    c.write(str(p))
    return p


def test_c3d_negative_description_length(folder: Path) -> None:
    """A description length byte over 127: ezc3d allocated ~12 GB for ~30 s before failing."""
    p = _c3d(folder)
    b = bytearray(p.read_bytes())
    i = b.index(b"\x04RATE") + 1  # POINT:RATE: name, offset (2), type, 0 dims, 4 bytes, description
    assert b[i + 7] == 0 and b[i + 12] == 0
    b[i + 12] = 0x92
    p.write_bytes(bytes(b))
    with pytest.raises(MarkerFileError, match="description length of 146"):
        check_read(read_c3d_points, p, ())


def test_c3d_infinite_point(folder: Path) -> None:
    with pytest.raises(MarkerFileError, match="infinite"):
        check_read(read_c3d_points, _c3d(folder, inf_point=True), ())


def test_c3d_zero_rate_is_unknown(folder: Path) -> None:
    """POINT:RATE 0 (header and parameter) came back as rate_hz 0."""
    p = _c3d(folder)
    b = bytearray(p.read_bytes())
    hundred = np.float32(100.0).tobytes()
    for at in (20, b.index(b"RATE") + 8):  # the header's rate, POINT:RATE's value
        assert b[at : at + 4] == hundred
        b[at : at + 4] = bytes(4)
    p.write_bytes(bytes(b))
    out = check_read(read_c3d_points, p)
    assert out is not None and out.rate_hz is None


# ---- calibration.yaml and scene folders -------------------------------------------------------------
_CALIB = """%YAML:1.0
---
names: [cam0]
K_cam0: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: {data}
"""


def test_calibration_matrix_of_text(folder: Path) -> None:
    """A matrix whose data are not numbers: cv2.error from FileNode.mat()."""
    data = _CALIB.format(data="[ a, b, c, d, e, f, g, h, i ]").encode()
    msg = _raises(folder, "calibration.yaml", data, read_calibration, CalibrationError)
    assert "K_cam0" in msg


def test_scene_dir_errors_are_input_errors(folder: Path) -> None:
    """SceneDirError was a plain ValueError; the readers' errors are InputErrors."""
    assert issubclass(SceneDirError, InputError)
    truncated = b'{"format": "armtrack-scene-tr'
    _raises(folder, "truth.json", truncated, lambda p: SceneDir(p.parent).read_truth(), InputError)


def test_calibration_non_utf8_camera_name(folder: Path) -> None:
    """A byte that is not UTF-8 in a string node: UnicodeDecodeError from FileNode.string()."""
    data = b"%YAML:1.0\n---\nnames: [ \x80cam0 ]\n"
    assert "UTF-8" in _raises(folder, "calibration.yaml", data, read_calibration, CalibrationError)


@pytest.mark.parametrize("provenance", ["0", 1, [1]], ids=["str", "int", "list"])
def test_model_provenance_not_a_mapping(folder: Path, provenance: object) -> None:
    """A model file whose provenance is not a mapping: ValueError / TypeError from the model."""
    doc = json.loads(_model_json())
    doc["provenance"] = provenance
    data = json.dumps(doc).encode()
    _raises(folder, "model.json", data, JointLimitModel.load, ModelFileError)


@functools.cache
def _model_json() -> str:
    """A tiny valid model file: a short fit of a few hundred orientations (seeded)."""
    from armtrack.limits.synth import SyntheticSubject

    q = SyntheticSubject().sample_valid(400, torch.Generator().manual_seed(0))
    model = JointLimitModel.fit(q, {"guided": {"steps": 10, "refine_rounds": 0}})
    with tempfile.TemporaryDirectory() as d:
        model.save(Path(d) / "model.json")
        return (Path(d) / "model.json").read_text()
