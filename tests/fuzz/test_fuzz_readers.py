"""Fuzz every reader: it returns data or raises its documented InputError naming the file.

Two kinds of input per reader, both drawn by hypothesis (derandomized, so repeatable):

- mutations of seed files (the real recordings in ../shared/realdata when present, the
  project's own outputs: a fitted model file, the sample scene folder's calibration.yaml,
  truth.json and PNG frames, sample_scenes/*/scene.yaml, configs/**/*.yaml): truncation, bit
  flips, byte insertions and deletions, repeated spans, numbers replaced by NaN / inf / huge
  counts / wrong signs, mixed line endings, non-UTF-8 bytes;
- structured inputs: plausible headers with random counts, units and cells (TRC, marker CSV,
  BVH, quaternion CSV), and config files with one value replaced by a random one.

Each case runs under a time limit (conftest.time_limit) and must leave no file behind.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import yaml
from fuzz_support import LONG, REALDATA, REPO, check_read
from hypothesis import given, settings
from hypothesis import strategies as st

from armtrack.config import ConfigError
from armtrack.limits import JointLimitModel
from armtrack.limits.io import read_markers
from armtrack.limits.io.bvh import read_bvh_markers, read_bvh_points
from armtrack.limits.io.c3d import read_c3d_points
from armtrack.limits.io.common import LabelledPoints, MarkerData, MarkerFileError
from armtrack.limits.io.markerset import load_markerset
from armtrack.limits.io.poses import read_poses
from armtrack.limits.io.trc import read_trc_points
from armtrack.limits.model_file import ModelFileError
from armtrack.tracker.experiments.experiment import load_experiment
from armtrack.tracker.sensing.cameras import CalibrationError, load_rig, read_calibration
from armtrack.tracker.synthetic.scene import load_scene
from armtrack.tracker.synthetic.scene_dir import SceneDir, SceneDirError
from armtrack.tracker.synthetic.upper_scene import load_upper_scene

#: Examples per test: a few dozen for CI, thousands with HYPOTHESIS_PROFILE=fuzz (FUZZ_EXAMPLES=N
#: sets another count).
EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", settings().max_examples if LONG else 20))
fuzz = settings(max_examples=EXAMPLES)

SCENE = REPO / "sample_scenes" / "inverted_arm"

# ---- mutations ------------------------------------------------------------------------------------
_NUMBER = re.compile(rb"-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?")
_REPLACEMENTS = [
    b"nan",
    b"NaN",
    b"inf",
    b"-inf",
    b"1e309",
    b"-1e309",
    b"99999999999",
    b"2147483648",
    b"4294967295",
    b"-1",
    b"0",
    b"-0",
    b"1e-320",
    b"",
    b"x",
    b"0x10",
    b"1,5",
    b"1e",
    b".",
]
_JUNK = [
    b"\xff",
    b"\xfe\xff",
    b"\x80",
    b"\xc3\x28",
    b"\x00",
    b"\r",
    b"\r\n",
    b"\n\r",
    b"\t",
    b",",
    b"{",
    b"}",
    b"[",
    b"]",
    b":",
    b"- ",
    b"!!",
    b"&a",
    b"*a",
    b"%",
    b"\xef\xbb\xbf",
]

_POS = st.integers(0, 2**24)  # an offset, taken modulo the data's length
_op = st.one_of(
    st.tuples(st.just("truncate"), _POS),
    st.tuples(st.just("flip"), _POS, st.integers(0, 7)),
    st.tuples(st.just("flip_head"), st.integers(0, 1023), st.integers(0, 7)),
    st.tuples(st.just("insert"), _POS, st.binary(min_size=1, max_size=8)),
    st.tuples(st.just("junk"), _POS, st.sampled_from(_JUNK)),
    st.tuples(st.just("delete"), _POS, st.integers(1, 64)),
    st.tuples(st.just("repeat"), _POS, st.integers(1, 200), st.integers(2, 4)),
    st.tuples(st.just("number"), _POS, st.sampled_from(_REPLACEMENTS)),
    st.tuples(st.just("endings"), st.sampled_from([b"\r\n", b"\r"]), st.integers(2, 5)),
)
mutations = st.lists(_op, min_size=1, max_size=4)


def mutate(data: bytes, ops: list[tuple[Any, ...]]) -> bytes:
    """``data`` with each operation of ``ops`` applied in turn (offsets modulo the length)."""
    for op in ops:
        n = max(len(data), 1)
        kind, *args = op
        if kind == "truncate":
            data = data[: args[0] % n]
        elif kind in ("flip", "flip_head") and data:
            i = args[0] % len(data)
            data = data[:i] + bytes([data[i] ^ (1 << args[1])]) + data[i + 1 :]
        elif kind in ("insert", "junk"):
            i = args[0] % (len(data) + 1)
            data = data[:i] + args[1] + data[i:]
        elif kind == "delete":
            i = args[0] % n
            data = data[:i] + data[i + args[1] :]
        elif kind == "repeat":
            i = args[0] % n
            data = data[:i] + data[i : i + args[1]] * args[2] + data[i:]
        elif kind == "number":
            spans = [m.span() for m in _NUMBER.finditer(data)]
            if spans:
                a, b = spans[args[0] % len(spans)]
                data = data[:a] + args[1] + data[b:]
        elif kind == "endings":
            parts = data.split(b"\n")
            data = (
                b"".join(
                    p + (args[0] if k % args[1] == 0 else b"\n") for k, p in enumerate(parts[:-1])
                )
                + parts[-1]
            )
    return data


def _head_lines(data: bytes, n: int) -> bytes:
    """The first ``n`` lines of ``data`` (the whole file in the long profile)."""
    return data if LONG else b"".join(data.splitlines(keepends=True)[:n])


def _real(rel: str) -> bytes | None:
    p = REALDATA / rel
    return p.read_bytes() if p.is_file() else None


def _short_bvh(data: bytes) -> bytes:
    """A real BVH cut to its hierarchy and 10 frames, its Frames: count fixed (short profile)."""
    if LONG:
        return data
    head, _, motion = data.partition(b"MOTION")
    lines = motion.splitlines(keepends=True)
    frames = [ln for ln in lines if re.match(rb"\s*-?\d", ln)][:10]
    ft = next(ln for ln in lines if ln.startswith(b"Frame Time"))
    return head + b"MOTION\nFrames: 10\n" + ft + b"".join(frames)


def _seeds(**items: bytes | Callable[[], bytes | None] | None) -> list[Any]:
    """pytest params ``(name, bytes)``: a seed whose source is absent is skipped."""
    out = []
    for name, src in items.items():
        out.append(pytest.param(name, src, id=name))
    return out


def _materialise(src: Any) -> bytes:
    data = src() if callable(src) else src
    if data is None:
        pytest.skip("seed file absent (../shared/realdata not here)")
    return data


def _in_tmp(name: str, data: bytes, read: Callable[[Path], Any], errors: Any) -> Any:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / name
        p.write_bytes(data)
        return check_read(read, p, errors)


# ---- what a successful read must hold -------------------------------------------------------------
def _no_inf(a: np.ndarray, what: str) -> None:
    a = np.asarray(a, dtype=np.float64)
    assert not np.isinf(a).any(), f"{what}: infinite values returned (NaN marks a missing value)"


def _rate(rate_hz: float | None) -> None:
    assert rate_hz is None or (math.isfinite(rate_hz) and rate_hz > 0), f"rate {rate_hz}"


def check_points(out: object) -> None:
    """Positions of the right shapes, no ±inf (NaN = missing), a positive rate or None."""
    if isinstance(out, LabelledPoints):
        _rate(out.rate_hz)
        assert out.points.ndim == 3 and out.points.shape[1:] == (len(out.labels), 3)
        _no_inf(out.points, "points")
    elif isinstance(out, MarkerData):
        _rate(out.rate_hz)
        for k, v in out.markers.items():
            assert v.shape == (out.n_frames, 3), k
            _no_inf(v, k)


# ---- marker files ---------------------------------------------------------------------------------
def _read_c3d(p: Path) -> None:
    check_points(read_c3d_points(p))


C3D_SEEDS = _seeds(
    cmu=lambda: _real("cmu_c3d/cmu_02_05.c3d"),
    pyomeca=lambda: _real("pyomeca/markers_analogs.c3d"),
)


@pytest.mark.parametrize(("name", "src"), C3D_SEEDS)
@fuzz
@given(ops=mutations)
def test_c3d_mutations(name: str, src: Any, ops: list) -> None:
    _in_tmp("trial.c3d", mutate(_materialise(src), ops), _read_c3d, MarkerFileError)


def _read_trc(p: Path) -> None:
    check_points(read_trc_points(p))


TRC_SEEDS = _seeds(
    tiny=(REPO / "tests" / "data" / "io" / "tiny.trc").read_bytes(),
    aberdeen=lambda: (d := _real("aberdeen_nl001/ABD_NL001_FP03.trc")) and _head_lines(d, 40),
    pose2sim=lambda: (
        (d := _real("pose2sim/S00_P00_T01_BalancingTrial_0-100.trc")) and _head_lines(d, 40)
    ),
    pyomeca=lambda: (d := _real("pyomeca/markers.trc")) and _head_lines(d, 40),
)


@pytest.mark.parametrize(("name", "src"), TRC_SEEDS)
@fuzz
@given(ops=mutations)
def test_trc_mutations(name: str, src: Any, ops: list) -> None:
    _in_tmp("trial.trc", mutate(_materialise(src), ops), _read_trc, MarkerFileError)


_cell = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(2**70), 2**70).map(str),
    st.sampled_from(["", " ", "nan", "inf", "-inf", "1e400", "abc", "1.2.3", "\u00e9", "１"]),
)
_units = st.sampled_from(["m", "mm", "cm", "M", "MM", "in", "", "furlong", "m ", "\u00b5m"])
_count = st.one_of(
    st.integers(-3, 12).map(str),
    st.sampled_from(["2147483648", "1000000000000", "1e30", "inf", "nan", "-inf", "1.5", "x"]),
)
_eol = st.sampled_from(["\n", "\r\n", "\r"])


@st.composite
def trc_text(draw: st.DrawFn) -> bytes:
    """A TRC file with a plausible layout and random header counts, units and cells."""
    sep = draw(st.sampled_from(["\t", ","]))
    eol = draw(_eol)
    n_markers = draw(st.integers(0, 4))
    labels = [
        draw(st.sampled_from(["GH", "LE", "ME", "RSHO", "", "a:b", "x\ty"]))
        for _ in range(n_markers)
    ]
    rows = [
        sep.join(["PathFileType", "4", "(X/Y/Z)", "f.trc"]),
        sep.join(
            [
                "DataRate",
                "CameraRate",
                "NumFrames",
                "NumMarkers",
                "Units",
                "OrigDataRate",
                "OrigDataStartFrame",
                "OrigNumFrames",
            ]
        ),
        sep.join(
            [
                draw(_cell),
                draw(_cell),
                draw(_count),
                draw(_count),
                draw(_units),
                "60",
                "1",
                draw(_count),
            ]
        ),
        sep.join(["Frame#", "Time", *[x for lab in labels for x in (lab, "", "")]]),
        sep.join(["", "", *[f"{a}{k + 1}" for k in range(n_markers) for a in "XYZ"]]),
        "",
    ]
    for f in range(draw(st.integers(0, 4))):
        n_cells = draw(st.integers(0, 3 * n_markers + 2))
        rows.append(sep.join([str(f + 1), draw(_cell), *[draw(_cell) for _ in range(n_cells)]]))
    return (eol.join(rows) + eol).encode("utf-8")


@fuzz
@given(data=trc_text())
def test_trc_structured(data: bytes) -> None:
    _in_tmp("trial.trc", data, _read_trc, MarkerFileError)


def _read_bvh(p: Path) -> None:
    check_points(read_bvh_points(p))
    try:
        check_points(read_bvh_markers(p))
    except MarkerFileError as err:  # a bad file, or one without RightShoulder
        assert p.name in str(err)


BVH_SEEDS = _seeds(
    tiny=(REPO / "tests" / "data" / "io" / "tiny.bvh").read_bytes(),
    cmu=lambda: (d := _real("cmu_bvh/131_01.bvh")) and _short_bvh(d),
)


@pytest.mark.parametrize(("name", "src"), BVH_SEEDS)
@fuzz
@given(ops=mutations)
def test_bvh_mutations(name: str, src: Any, ops: list) -> None:
    _in_tmp("motion.bvh", mutate(_materialise(src), ops), _read_bvh, MarkerFileError)


@st.composite
def bvh_text(draw: st.DrawFn) -> bytes:
    """A BVH file with random channel lists, frame counts, frame time and values."""
    chans = ["Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"]
    eol = draw(_eol)
    lines, n_ch = ["HIERARCHY"], 0
    names = ["Hips", "RightShoulder", "RightElbow", "RightWrist"]
    depth = draw(st.integers(1, 4))
    for k in range(depth):
        lines.append(("ROOT " if k == 0 else "JOINT ") + names[k])
        lines.append("{")
        lines.append("OFFSET " + " ".join(draw(_cell) for _ in range(3)))
        c = draw(st.lists(st.sampled_from([*chans, "Wrotation"]), max_size=6))
        lines.append(
            f"CHANNELS {draw(st.sampled_from([str(len(c)), *map(str, range(-1, 7))]))} "
            + " ".join(c)
        )
        n_ch += len(c)
    lines += ["End Site", "{", "OFFSET 0 -1 0", "}"] + ["}"] * depth
    n_frames = draw(st.integers(0, 3))
    lines += [
        "MOTION",
        f"Frames: {draw(st.sampled_from([str(n_frames), *_count_values]))}",
        f"Frame Time: {draw(_cell)}",
    ]
    for _ in range(n_frames):
        lines.append(" ".join(draw(_cell) for _ in range(draw(st.integers(0, n_ch + 1)))))
    return (eol.join(lines) + eol).encode("utf-8")


_count_values = ["0", "-1", "1.5", "2147483648", "1000000000000", "x"]


@fuzz
@given(data=bvh_text())
def test_bvh_structured(data: bytes) -> None:
    _in_tmp("motion.bvh", data, _read_bvh, MarkerFileError)


def _read_any(p: Path) -> None:
    check_points(read_markers(p))


_CSV = (
    b"frame,shoulder_x,shoulder_y,shoulder_z,elbow_x,elbow_y,elbow_z\n"
    b"1,0.0,0.0,0.0,10.5,-300.25,1.0\n2,0.5,,0.0,11.0,-299.0,1.5\n3,1.0,0.5,0.25,12.0,-298.0,2.0\n"
)


@fuzz
@given(ops=mutations)
def test_marker_csv_mutations(ops: list) -> None:
    _in_tmp("markers.csv", mutate(_CSV, ops), _read_any, MarkerFileError)


@st.composite
def marker_csv_text(draw: st.DrawFn) -> bytes:
    """A marker CSV with random names, suffixes, frame numbers and cells."""
    eol = draw(_eol)
    names = draw(
        st.lists(st.sampled_from(["shoulder", "elbow", "IJ", "wrist", "", "a b"]), max_size=3)
    )
    suffix = draw(st.sampled_from(["xyz", "xyz", "XYZ", "xyy", "abc"]))
    header = ["frame", *[f"{n}_{a}" for n in names for a in suffix]]
    rows = [",".join(header)]
    for _ in range(draw(st.integers(0, 4))):
        frame = draw(st.one_of(st.integers(-2, 5).map(str), _cell))
        rows.append(
            ",".join([frame, *[draw(_cell) for _ in range(draw(st.integers(0, len(header))))]])
        )
    return (eol.join(rows) + eol).encode("utf-8")


@fuzz
@given(data=marker_csv_text(), units=st.sampled_from([None, "m", "mm"]))
def test_marker_csv_structured(data: bytes, units: str | None) -> None:
    _in_tmp(
        "markers.csv", data, lambda p: check_points(read_markers(p, units=units)), MarkerFileError
    )


# ---- quaternion / pose CSV ------------------------------------------------------------------------
def _read_poses(p: Path) -> None:
    out = read_poses(p)
    if out.quaternions is not None:
        q = np.asarray(out.quaternions)
        assert q.ndim == 2 and q.shape[1] == 4 and len(out.reasons) == len(q)
        _no_inf(q, "quaternions")
    check_points(out.markers)


_POSES = b"frame,w,x,y,z\n1,1,0,0,0\n2,0.7071,0.7071,0,0\n3,,0,0,0\n4,0.5,0.5,0.5,0.5\n"


@fuzz
@given(ops=mutations)
def test_poses_mutations(ops: list) -> None:
    _in_tmp("poses.csv", mutate(_POSES, ops), _read_poses, MarkerFileError)


@fuzz
@given(rows=st.lists(st.lists(_cell, min_size=0, max_size=6), max_size=5), eol=_eol)
def test_poses_structured(rows: list[list[str]], eol: str) -> None:
    text = eol.join(["frame,w,x,y,z", *(",".join(r) for r in rows)]) + eol
    _in_tmp("poses.csv", text.encode("utf-8"), _read_poses, MarkerFileError)


# ---- YAML and JSON files: byte mutations and random values at random keys -------------------------
_scalar = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**64), 2**64),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.sampled_from(["", "~", "nan", ".inf", "-.inf", "1e999", "yes", "mm", "m", "cm", "cam0"]),
)
_value = st.recursive(
    _scalar,
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=6,
)


def _paths(doc: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path into a nested dict / list."""
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, (*prefix, i))
    return out


def replace_at(doc: Any, path: tuple, value: Any) -> Any:
    """A copy of ``doc`` with the value at ``path`` replaced (``path == ()``: the whole document)."""
    if not path:
        return value
    doc = json.loads(json.dumps(doc))  # deep copy (our seeds are JSON-compatible)
    node = doc
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return doc


def _json_compatible(doc: Any) -> Any:
    return json.loads(json.dumps(doc, default=str))


@functools.cache
def _model_file() -> bytes:
    """A model file from a quick fit (seeded)."""
    from armtrack.limits.synth import SyntheticSubject

    q = SyntheticSubject().sample_valid(400, torch.Generator().manual_seed(0))
    model = JointLimitModel.fit(q, {"guided": {"steps": 10, "refine_rounds": 0}})
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "model.json"
        model.save(p)
        return p.read_bytes()


def _read_model(p: Path) -> None:
    model = JointLimitModel.load(p)
    assert model.side in ("right", "left")


def _rig_file(name: str) -> Callable[[], bytes]:
    return lambda: (REPO / "configs" / "rigs" / name).read_bytes()


def _read_scene(p: Path) -> None:
    load_scene(p)


def _read_upper_scene(p: Path) -> None:
    load_upper_scene(p)


def _read_calibration(p: Path) -> None:
    for rig in (read_calibration(p), SceneDir(p.parent).rig()):
        for cam in rig.cameras:
            assert np.isfinite(cam.K).all() and np.isfinite(cam.T_cam_world).all(), cam.name


def _read_truth(p: Path) -> None:
    t = SceneDir(p.parent).read_truth()
    assert len(t.frames) == len(t.records)


def _text(path: Path) -> Callable[[], bytes]:
    return lambda: path.read_bytes()


#: name → (file name to write, reader, documented errors, seed sources, seed parser or None)
DOCS: dict[str, tuple[str, Callable[[Path], Any], Any, dict[str, Any], Any]] = {
    "markerset": (
        "set.yaml",
        lambda p: load_markerset(p),
        MarkerFileError,
        {f.stem: _text(f) for f in sorted((REPO / "configs" / "markersets").glob("*.yaml"))},
        yaml.safe_load,
    ),
    "model": ("model.json", _read_model, ModelFileError, {"fit": _model_file}, json.loads),
    "scene": (
        "scene.yaml",
        _read_scene,
        ConfigError,
        {
            d: _text(REPO / "sample_scenes" / d / "scene.yaml")
            for d in ("reach", "wave", "circumduction", "inverted_arm")
        },
        yaml.safe_load,
    ),
    "upper_scene": (
        "scene.yaml",
        _read_upper_scene,
        ConfigError,
        {
            d: _text(REPO / "sample_scenes" / d / "scene.yaml")
            for d in ("upper_reach", "upper_wave", "upper_inverted_arm")
        },
        yaml.safe_load,
    ),
    "rig": (
        "rig.yaml",
        lambda p: load_rig(p),
        ConfigError,
        {n: _rig_file(n) for n in ("default.yaml", "tiny.yaml")},
        yaml.safe_load,
    ),
    "calibration": (
        "calibration.yaml",
        _read_calibration,
        (CalibrationError, SceneDirError),
        {"inverted_arm": _text(SCENE / "calibration.yaml")},
        None,
    ),
    "truth": (
        "truth.json",
        _read_truth,
        SceneDirError,
        {"inverted_arm": _text(SCENE / "truth.json")},
        json.loads,
    ),
    "experiment": (
        "experiment.yaml",
        lambda p: load_experiment(p),
        ConfigError,
        {f.stem: _text(f) for f in sorted((REPO / "configs" / "experiments").glob("*.yaml"))},
        yaml.safe_load,
    ),
}

DOC_SEEDS = [
    pytest.param(kind, seed, id=f"{kind}-{seed}") for kind, v in DOCS.items() for seed in v[3]
]


@pytest.mark.parametrize(("kind", "seed"), DOC_SEEDS)
@fuzz
@given(ops=mutations)
def test_document_mutations(kind: str, seed: str, ops: list) -> None:
    fname, read, errors, seeds, _ = DOCS[kind]
    _in_tmp(fname, mutate(seeds[seed](), ops), read, errors)


@pytest.mark.parametrize(
    ("kind", "seed"), [p for p in DOC_SEEDS if DOCS[p.values[0]][4] is not None]
)
@fuzz
@given(data=st.data())
def test_document_values(kind: str, seed: str, data: st.DataObject) -> None:
    fname, read, errors, seeds, parse = DOCS[kind]
    doc = _json_compatible(parse(seeds[seed]()))
    path = data.draw(st.sampled_from(_paths(doc)), label="key path")
    new = replace_at(doc, path, data.draw(_value, label="value"))
    text = (json.dumps(new) if fname.endswith(".json") else yaml.safe_dump(new)).encode()
    _in_tmp(fname, text, read, errors)


# ---- PNG frames -----------------------------------------------------------------------------------
_PNGS = {
    "image": ("images", lambda d: d.read_images(0, ["cam0"])),
    "depth": ("depth", lambda d: d.read_depth(0, ["cam0"])),
    "labels": ("labels", lambda d: d.read_labels(0, ["cam0"])),
}


@pytest.mark.parametrize("kind", list(_PNGS))
@fuzz
@given(ops=mutations)
def test_png_mutations(kind: str, ops: list) -> None:
    sub, read = _PNGS[kind]
    src = SCENE / sub / "cam0" / "000000.png"
    if not src.is_file():
        src = SCENE / "labels" / "cam0" / "000000.png"  # depth PNGs are not in the sample folder
    data = mutate(src.read_bytes(), ops)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / sub / "cam0" / "000000.png"
        p.parent.mkdir(parents=True)
        p.write_bytes(data)
        out = check_read(lambda _p: read(SceneDir(d)), p, SceneDirError)
        if out is not None:
            assert set(out) == {"cam0"}
            assert np.isfinite(np.asarray(out["cam0"], dtype=np.float64)).all()


def test_mutate_is_deterministic() -> None:
    ops = [("flip", 5, 3), ("insert", 2, b"\xff"), ("number", 1, b"nan"), ("endings", b"\r", 2)]
    assert mutate(b"a 1 2\nb 3\nc 4\n", ops) == mutate(b"a 1 2\nb 3\nc 4\n", ops)
    assert mutate(b"12345", [("truncate", 3)]) == b"123"
    assert math.isnan(float(mutate(b"1 2", [("number", 1, b"nan")]).split()[1]))
