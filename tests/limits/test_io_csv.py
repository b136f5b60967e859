"""Our marker CSV: round trips, NaN = empty cell, metres → mm, and every bad-input message."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from armtrack.limits.io import (
    MarkerData,
    MarkerFileError,
    read_markers,
    read_markers_csv,
    write_markers_csv,
)


def _arm(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        k: rng.normal(scale=300.0, size=(n, 3))
        for k in ("shoulder", "elbow", "wrist", "IJ", "extra")
    }


def test_round_trip_equal_with_nan(tmp_path: Path) -> None:
    m = _arm(6)
    m["elbow"][2, 1] = np.nan
    m["wrist"][4] = np.nan
    frames = np.arange(10, 16)
    p = tmp_path / "m.csv"
    write_markers_csv(p, m, frames, decimals=6)
    d = read_markers_csv(p)
    assert isinstance(d, MarkerData)
    assert list(d.markers) == list(m)
    assert d.frame_numbers.dtype == np.int64 and d.frame_numbers.tolist() == frames.tolist()
    for k in m:
        assert d.markers[k].shape == (6, 3) and d.markers[k].dtype == np.float64
        np.testing.assert_allclose(d.markers[k], m[k], atol=1e-6, equal_nan=True)
    assert np.isnan(d.markers["elbow"][2, 1]) and not np.isnan(d.markers["elbow"][2, 0])
    assert d.units == "mm" and d.source_units == "mm" and d.rate_hz is None
    assert d.source == str(p) and d.labels["shoulder"] == ["shoulder"]


def test_header_contract_and_empty_cells(tmp_path: Path) -> None:
    p = tmp_path / "m.csv"
    write_markers_csv(p, {"shoulder": [[1.0, np.nan, 3.0]], "C7": [[4.0, 5.0, 6.0]]}, decimals=1)
    lines = p.read_text().splitlines()
    assert lines[0] == "frame,shoulder_x,shoulder_y,shoulder_z,C7_x,C7_y,C7_z"
    assert lines[1] == "0,1.0,,3.0,4.0,5.0,6.0"


def test_metres_to_mm(tmp_path: Path) -> None:
    p = tmp_path / "m.csv"
    p.write_text("frame,shoulder_x,shoulder_y,shoulder_z\n1,0.25,-0.5,\n2,nan,1,2\n")
    d = read_markers_csv(p, units="m")
    np.testing.assert_array_equal(
        d.markers["shoulder"], [[250.0, -500.0, np.nan], [np.nan, 1000.0, 2000.0]]
    )
    assert d.units == "mm" and d.source_units == "m"


def test_read_markers_dispatches_csv(tmp_path: Path) -> None:
    p = tmp_path / "m.csv"
    write_markers_csv(p, _arm(3))
    d = read_markers(p)
    np.testing.assert_allclose(d.markers["wrist"], _arm(3)["wrist"], atol=1e-3)


finite = st.floats(-1e5, 1e5, allow_nan=False, allow_infinity=False)


@given(
    pos=arrays(
        np.float64, st.tuples(st.integers(0, 8), st.just(3)), elements=finite | st.just(np.nan)
    ),
    start=st.integers(-5, 10_000),
)
def test_property_round_trip(
    tmp_path_factory: pytest.TempPathFactory, pos: np.ndarray, start: int
) -> None:
    p = tmp_path_factory.mktemp("rt") / "m.csv"
    frames = np.arange(start, start + len(pos))
    write_markers_csv(p, {"shoulder": pos, "wrist": pos[::-1].copy()}, frames, decimals=4)
    d = read_markers_csv(p)
    assert d.frame_numbers.tolist() == frames.tolist()
    np.testing.assert_allclose(d.markers["shoulder"], pos, atol=5.1e-5, equal_nan=True)
    np.testing.assert_array_equal(np.isnan(d.markers["wrist"]), np.isnan(pos[::-1]))


@pytest.mark.parametrize(
    ("text", "needles"),
    [
        ("", ["empty", "frame,<name>_x"]),
        ("\n\n", ["empty"]),
        ("time,a_x,a_y,a_z\n1,1,2,3\n", ["line 1", "column 1", "start with 'frame'", "'time'"]),
        ("frame,a_x,a_y\n", ["line 1", "triplets", "a_x, a_y"]),
        ("frame,a_x,a_z,a_y\n", ["line 1", "column 2", "a_x,a_z,a_y", "together and in order"]),
        ("frame,a_x,a_y,a_z,b_x,b_y,b_z,a_x,a_y,a_z\n", ["line 1", "column 8", "duplicate", "'a'"]),
        ("frame,a_x,a_y,a_z\n1,1,2,3\n2,1,2\n", ["line 3", "expected 4 cells", "got 3"]),
        ("frame,a_x,a_y,a_z\n1,1,2,3,4\n", ["line 2", "expected 4 cells", "got 5"]),
        ("frame,a_x,a_y,a_z\n1,1,oops,3\n", ["line 2", "column 3", "(a_y)", "'oops'"]),
        ("frame,a_x,a_y,a_z\n1,1,2,inf\n", ["line 2", "column 4", "(a_z)"]),
        ("frame,a_x,a_y,a_z\n1.5,1,2,3\n", ["line 2", "column 1", "integer frame number", "'1.5'"]),
        ("frame,a_x,a_y,a_z\n,1,2,3\n", ["line 2", "column 1", "integer frame number"]),
    ],
)
def test_bad_input_messages(tmp_path: Path, text: str, needles: list[str]) -> None:
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(MarkerFileError) as err:
        read_markers_csv(p)
    msg = str(err.value)
    assert str(p) in msg
    for needle in needles:
        assert needle in msg, f"{needle!r} not in {msg!r}"


def test_missing_file_and_bad_units(tmp_path: Path) -> None:
    with pytest.raises(MarkerFileError, match="not found"):
        read_markers_csv(tmp_path / "nope.csv")
    with pytest.raises(ValueError, match="units"):
        read_markers_csv(tmp_path / "nope.csv", units="km")  # type: ignore[arg-type]


def test_header_only_gives_zero_frames(tmp_path: Path) -> None:
    p = tmp_path / "m.csv"
    p.write_text("frame,a_x,a_y,a_z\n")
    d = read_markers_csv(p)
    assert d.n_frames == 0 and d.markers["a"].shape == (0, 3)


def test_writer_refuses_bad_input(tmp_path: Path) -> None:
    p = tmp_path / "m.csv"
    with pytest.raises(ValueError, match="non-empty mapping"):
        write_markers_csv(p, {})
    with pytest.raises(ValueError, match="comma"):
        write_markers_csv(p, {"a,b": np.zeros((1, 3))})
    with pytest.raises(ValueError, match=r"expected 2 frames"):
        write_markers_csv(p, {"a": np.zeros((2, 3)), "b": np.zeros((1, 3))})
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        write_markers_csv(p, {"a": np.zeros((2, 2))})
    with pytest.raises(ValueError, match="frame_numbers"):
        write_markers_csv(p, {"a": np.zeros((2, 3))}, [1])
    with pytest.raises(ValueError, match="whole numbers"):
        write_markers_csv(p, {"a": np.zeros((2, 3))}, [1.0, 1.5])
    assert not p.exists()


def test_writer_accepts_torch_and_ints(tmp_path: Path) -> None:
    import torch

    p = tmp_path / "m.csv"
    write_markers_csv(
        p,
        {"a": torch.ones(2, 3), "b": np.ones((2, 3), dtype=np.int64), "c": [[1, 1, 1]] * 2},
        decimals=0,
    )
    assert p.read_text().splitlines()[1] == "0,1,1,1,1,1,1,1,1,1"


# ------------------------------------------------------------- issue 16: case, duplicates, units


def _write_arm_csv(path: Path, header: str, scale: float = 1.0, frames: str = "1,2,3") -> None:
    """Three frames of a 300 mm upper arm and a 250 mm forearm, written ``scale`` × mm."""
    rows = [
        f"{f},{0 * scale},{0 * scale},{0 * scale},{300 * scale},{0 * scale},{0 * scale},"
        f"{300 * scale},{250 * scale},{0 * scale}"
        for f in frames.split(",")
    ]
    path.write_text(header + "\n" + "\n".join(rows) + "\n")


def test_header_matching_ignores_case(tmp_path: Path) -> None:
    p = tmp_path / "upper.csv"
    _write_arm_csv(
        p, "FRAME,SHOULDER_X,SHOULDER_Y,SHOULDER_Z,Elbow_x,Elbow_y,Elbow_z,WRIST_x,wrist_Y,wrist_z"
    )
    d = read_markers(p)
    assert list(d.markers) == ["shoulder", "elbow", "wrist"]
    assert d.labels["shoulder"] == ["SHOULDER"] and d.labels["elbow"] == ["Elbow"]
    np.testing.assert_allclose(d.markers["elbow"][0], [300.0, 0.0, 0.0])


def test_header_names_equal_but_for_case_are_ambiguous(tmp_path: Path) -> None:
    p = tmp_path / "amb.csv"
    p.write_text(
        "frame,Shoulder_x,Shoulder_y,Shoulder_z,shoulder_x,shoulder_y,shoulder_z\n1,0,0,0,1,1,1\n"
    )
    with pytest.raises(MarkerFileError) as err:
        read_markers_csv(p)
    msg = str(err.value)
    assert "ambiguous" in msg and "'Shoulder'" in msg and "'shoulder'" in msg and "column 5" in msg


def test_duplicate_frame_numbers_are_refused(tmp_path: Path) -> None:
    p = tmp_path / "dup.csv"
    _write_arm_csv(
        p,
        "frame,shoulder_x,shoulder_y,shoulder_z,elbow_x,elbow_y,elbow_z,wrist_x,wrist_y,wrist_z",
        frames="1,2,2,3,3",
    )
    with pytest.raises(MarkerFileError) as err:
        read_markers_csv(p)
    msg = str(err.value)
    assert "duplicate frame numbers" in msg and "2 (lines 3, 4)" in msg and "3 (lines 5, 6)" in msg


HEADER = "frame,shoulder_x,shoulder_y,shoulder_z,elbow_x,elbow_y,elbow_z,wrist_x,wrist_y,wrist_z"


def test_metres_read_as_millimetres_warn_naming_units(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    p = tmp_path / "metres.csv"
    _write_arm_csv(p, HEADER, scale=1e-3)
    with caplog.at_level(logging.WARNING):
        d = read_markers(p)
    np.testing.assert_allclose(d.markers["elbow"][0], [0.3, 0.0, 0.0])  # read as asked, warned
    assert "not human-sized" in caplog.text and "pass --units m" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        read_markers(p, units="m")
    assert "human-sized" not in caplog.text


def test_millimetres_read_as_metres_warn(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    p = tmp_path / "mm.csv"
    _write_arm_csv(p, HEADER)
    with caplog.at_level(logging.WARNING):
        read_markers(p)
    assert "human-sized" not in caplog.text
    with caplog.at_level(logging.WARNING):
        read_markers(p, units="m")
    assert "pass --units mm" in caplog.text


def test_bad_units_name_the_option(tmp_path: Path) -> None:
    p = tmp_path / "mm.csv"
    _write_arm_csv(p, HEADER)
    with pytest.raises(MarkerFileError, match=r"--units 'furlong'.*'mm' or 'm'"):
        read_markers(p, units="furlong")
