"""C3D (through ezc3d): labels, units → mm, rate, first frame, missing points."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from armtrack.limits.io import MarkerFileError, read_c3d_points, read_markers

ezc3d = pytest.importorskip("ezc3d")


def _write(path: Path, units: str = "m") -> np.ndarray:
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [50]
    c["parameters"]["POINT"]["LABELS"]["value"] = (
        "Subject:GH",
        "Subject:LE",
        "Subject:ME",
        "Subject:US",
    )
    c["parameters"]["POINT"]["UNITS"]["value"] = [units]
    pts = np.ones((4, 4, 3))
    xyz = np.arange(36, dtype=float).reshape(3, 4, 3) * 0.01
    pts[:3] = xyz
    pts[:3, 1, 2] = np.nan
    c["data"]["points"] = pts
    c.write(str(path))
    return np.transpose(xyz, (2, 1, 0))  # (frames, points, 3) in the file unit


def test_read_points(tmp_path: Path) -> None:
    p = tmp_path / "t.c3d"
    xyz = _write(p)
    r = read_c3d_points(p)
    assert r.labels == ["Subject:GH", "Subject:LE", "Subject:ME", "Subject:US"]
    assert r.rate_hz == 50.0 and r.source_units == "m" and r.frame_numbers.tolist() == [0, 1, 2]
    expect = xyz * 1000.0
    expect[2, 1] = np.nan
    np.testing.assert_allclose(r.points, expect, rtol=1e-6, equal_nan=True)  # float32 in the file


def test_read_markers_with_set(tmp_path: Path) -> None:
    p = tmp_path / "t.c3d"
    xyz = _write(p, units="mm")
    d = read_markers(p, markerset={"shoulder": "GH", "elbow": ["LE", "ME"], "wrist": "us"})
    np.testing.assert_allclose(d.markers["elbow"][0], (xyz[0, 1] + xyz[0, 2]) / 2, rtol=1e-6)
    assert np.isnan(d.markers["elbow"][2]).all()
    assert d.labels["wrist"] == ["Subject:US"]


def test_no_markerset_lists_labels(tmp_path: Path) -> None:
    p = tmp_path / "t.c3d"
    _write(p)
    with pytest.raises(MarkerFileError) as err:
        read_markers(p)
    msg = str(err.value)
    for needle in (str(p), "Subject:GH", "--markerset", "isb", "cmu", "pose2sim", "shoulder"):
        assert needle in msg


def test_not_a_c3d(tmp_path: Path) -> None:
    p = tmp_path / "bad.c3d"
    p.write_bytes(b"\x00" * 64)
    with pytest.raises(MarkerFileError, match="not a readable C3D file"):
        read_c3d_points(p)


def test_truncated_file_warns_with_both_counts(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A C3D cut short (an interrupted copy) is read with a warning naming both frame counts."""
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [50]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("A", "B", "C", "D")
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    pts = np.ones((4, 4, 200))
    pts[:3] = np.random.default_rng(0).normal(size=(3, 4, 200))
    c["data"]["points"] = pts
    whole = tmp_path / "whole.c3d"
    c.write(str(whole))
    with caplog.at_level(logging.WARNING, logger="armtrack.limits.io.c3d"):
        assert read_c3d_points(whole).points.shape[0] == 200
    assert "truncated" not in caplog.text
    cut = tmp_path / "cut.c3d"
    data = whole.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with caplog.at_level(logging.WARNING, logger="armtrack.limits.io.c3d"):
        r = read_c3d_points(cut)
    n = r.points.shape[0]
    assert 0 < n < 200
    assert f"the header says 200 frames but the file holds {n}" in caplog.text
    assert "truncated" in caplog.text


def test_bad_units_option_blames_the_option(tmp_path: Path) -> None:
    p = tmp_path / "t.c3d"
    _write(p)
    with pytest.raises(MarkerFileError) as err:
        read_c3d_points(p, units="furlong")
    msg = str(err.value)
    assert "--units" in msg and "POINT:UNITS" not in msg
    assert "'furlong'" in msg and "mm, cm, dm, m, in" in msg
