"""Pose tables (quaternions or markers) and result tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from armtrack.limits.io import MarkerFileError, read_poses, write_markers_csv, write_rows_csv


def test_convention_quaternion_table_wxyz(tmp_path: Path) -> None:
    p = tmp_path / "poses.csv"
    p.write_text(
        "frame,w,x,y,z\n"
        "1,1,0,0,0\n"
        "2,0.7071068,0.7071068,0,0\n"
        "3,,0,0,0\n"
        "4,nan,0,0,0\n"
        "5,0,0,0,0\n"
        "6,0.5,0,0,0\n"
        "7,1.0004,0,0,0\n"
        "8,inf,0,0,0\n"
    )
    r = read_poses(p)
    assert r.kind == "quaternions" and r.markers is None and r.source == str(p)
    assert r.frame_numbers.tolist() == list(range(1, 9)) and r.quaternions.shape == (8, 4)
    np.testing.assert_allclose(r.quaternions[1], [2**-0.5, 2**-0.5, 0, 0], atol=1e-7)
    np.testing.assert_allclose(r.quaternions[6], [1, 0, 0, 0])  # normalised within 1e-3
    assert r.reasons[:2] == ["", ""] and r.reasons[6] == ""
    assert r.reasons[2] == r.reasons[3] == "missing or non-finite w"
    assert r.reasons[4] == "zero quaternion (no rotation)"
    assert r.reasons[5].startswith("not a unit quaternion (norm 0.5")
    assert r.reasons[7] == "missing or non-finite w"
    assert np.isnan(r.quaternions[[2, 3, 4, 5, 7]]).all()


def test_quaternion_table_errors(tmp_path: Path) -> None:
    p = tmp_path / "poses.csv"
    p.write_text("frame,x,y,z,w\n1,0,0,0,1\n")
    with pytest.raises(
        MarkerFileError, match=r"line 1: expected the quaternion header frame,w,x,y,z"
    ):
        read_poses(p)
    p.write_text("frame,w,x,y,z\n1,1,0,0\n")
    with pytest.raises(MarkerFileError, match=r"line 2: expected 5 cells"):
        read_poses(p)
    p.write_text("frame,w,x,y,z\n1,1,zero,0,0\n")
    with pytest.raises(MarkerFileError, match=r"line 2, column 3 \(x\).*'zero'"):
        read_poses(p)


def test_marker_file_as_poses(tmp_path: Path) -> None:
    p = tmp_path / "markers.csv"
    write_markers_csv(p, {k: np.ones((2, 3)) for k in ("shoulder", "elbow", "wrist")}, [5, 6])
    r = read_poses(p)
    assert r.kind == "markers" and r.quaternions is None and r.reasons == []
    assert r.frame_numbers.tolist() == [5, 6] and set(r.markers.markers) == {
        "shoulder",
        "elbow",
        "wrist",
    }


def test_write_rows_csv(tmp_path: Path) -> None:
    p = tmp_path / "out" / "r.csv"
    rows = [
        (1, True, 0.1, None, "a,b"),
        (np.int64(2), np.bool_(False), np.float32(0.5), float("nan"), torch.tensor(3.25)),
    ]
    write_rows_csv(p, ["frame", "inside", "d", "e", "note"], rows)
    assert p.read_text().splitlines() == [
        "frame,inside,d,e,note",
        '1,true,0.1,,"a,b"',
        "2,false,0.5,,3.25",
    ]
    with pytest.raises(ValueError, match=r"rows\[0\]: expected 2 cells"):
        write_rows_csv(tmp_path / "x.csv", ["a", "b"], [(1,)])
    assert not (tmp_path / "x.csv").exists()
    with pytest.raises(ValueError, match="header"):
        write_rows_csv(tmp_path / "x.csv", [], [])


@pytest.mark.parametrize(
    ("header", "needle"),
    [
        ("frame,w,x,y", "missing column z"),
        ("frame,w,x", "missing columns y, z"),
        ("FRAME,W,X,Y", "missing column z"),
        ("frame,w,x,y,z,z", "column z appears more than once"),
    ],
)
def test_quaternion_table_with_a_missing_column(tmp_path: Path, header: str, needle: str) -> None:
    """Not the marker-CSV message ("x/y/z triplet"): the quaternion table's, naming the column."""
    p = tmp_path / "q.csv"
    p.write_text(header + "\n" + "1," * (header.count(",")) + "\n")
    with pytest.raises(MarkerFileError) as err:
        read_poses(p)
    msg = str(err.value)
    assert needle in msg and "frame,w,x,y,z" in msg and "triplet" not in msg
