"""BVH: parsing, forward kinematics with per-joint channel orders (checked by hand), arm chain."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from armtrack.limits.io import (
    MarkerFileError,
    bvh_forward_kinematics,
    parse_bvh,
    read_bvh_points,
    read_markers,
)

TINY = Path(__file__).resolve().parents[1] / "data" / "io" / "tiny.bvh"

# Hand-worked positions (metres) of Hips, Chest, RightShoulder, RightElbow, RightWrist, End:
#  frame 0: root translated by (1, 2, 3), no rotation.
#  frame 1: RightShoulder ZXY with Z=90, X=90: R = Rz90·Rx90, so (0,-0.3,0) → Rx90 → (0,0,-0.3)
#           → Rz90 → (0,0,-0.3) (the other order would give (0.3, 0, 0)).
#  frame 2: RightElbow XZY with X=90, Z=90: R = Rx90·Rz90, so (0,-0.25,0) → Rz90 → (0.25,0,0)
#           → Rx90 → (0.25,0,0) (the other order would give (0, 0, -0.25)).
EXPECTED_M = np.array(
    [
        [[1, 2, 3], [1, 2.5, 3], [0.8, 2.5, 3], [0.8, 2.2, 3], [0.8, 1.95, 3], [0.8, 1.85, 3]],
        [
            [0, 0, 0],
            [0, 0.5, 0],
            [-0.2, 0.5, 0],
            [-0.2, 0.5, -0.3],
            [-0.2, 0.5, -0.55],
            [-0.2, 0.5, -0.65],
        ],
        [[0, 0, 0], [0, 0.5, 0], [-0.2, 0.5, 0], [-0.2, 0.2, 0], [0.05, 0.2, 0], [0.15, 0.2, 0]],
    ]
)


def test_parse_hierarchy_and_motion() -> None:
    s = parse_bvh(TINY)
    assert s.names == [
        "Hips",
        "Chest",
        "RightShoulder",
        "RightElbow",
        "RightWrist",
        "RightWrist_End",
    ]
    assert s.parents.tolist() == [-1, 0, 1, 2, 3, 4]
    assert s.channels[2] == ["Zrotation", "Xrotation", "Yrotation"]
    assert s.channels[3] == ["Xrotation", "Zrotation", "Yrotation"]
    assert s.motion.shape == (3, 18) and s.frame_time == pytest.approx(0.0333333)


def test_convention_channel_order_per_joint() -> None:
    pos = bvh_forward_kinematics(parse_bvh(TINY))
    np.testing.assert_allclose(pos, EXPECTED_M, atol=1e-9)


def test_points_in_mm_and_rate() -> None:
    r = read_bvh_points(TINY)  # default units: metres
    np.testing.assert_allclose(r.points, EXPECTED_M * 1000.0, atol=1e-6)
    assert r.rate_hz == 30.0 and r.frame_numbers.tolist() == [0, 1, 2]
    r_cm = read_bvh_points(TINY, units="cm")
    np.testing.assert_allclose(r_cm.points, EXPECTED_M * 10.0, atol=1e-9)


def test_read_markers_chain() -> None:
    d = read_markers(TINY, joint="RightShoulder")
    assert d.labels == {
        "shoulder": ["RightShoulder"],
        "elbow": ["RightElbow"],
        "wrist": ["RightWrist"],
        "neck": ["Hips"],
    }
    np.testing.assert_allclose(d.markers["wrist"], EXPECTED_M[:, 4] * 1000.0, atol=1e-6)
    np.testing.assert_allclose(d.markers["neck"], EXPECTED_M[:, 0] * 1000.0, atol=1e-6)
    # default joint for the right side, case-insensitive joint names
    d2 = read_markers(TINY, joint="rightshoulder")
    np.testing.assert_array_equal(d2.markers["elbow"], read_markers(TINY).markers["elbow"])


def test_markerset_on_joint_names() -> None:
    d = read_markers(
        TINY,
        markerset={
            "shoulder": "RightShoulder",
            "elbow": "RightElbow",
            "wrist": ["RightWrist", "RightWrist_End"],
        },
    )
    np.testing.assert_allclose(d.markers["wrist"][0], [800.0, 1900.0, 3000.0], atol=1e-6)


def test_unit_warning(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="armtrack.limits.io.bvh"):
        read_markers(TINY, units="mm")
    assert "not human-sized" in caplog.text and "'m'" in caplog.text


def test_errors(tmp_path: Path) -> None:
    with pytest.raises(
        MarkerFileError, match=r"no joint named 'LeftShoulder'.*RightShoulder.*--joint"
    ):
        read_markers(TINY, side="left")
    with pytest.raises(
        MarkerFileError, match=r"'RightWrist_End' has no child joint to serve as the wrist"
    ):
        read_markers(TINY, joint="RightWrist")
    with pytest.raises(MarkerFileError, match="unknown length unit"):
        read_markers(TINY, units="furlong")
    text = TINY.read_text()
    bad = tmp_path / "trunc.bvh"
    bad.write_text(text.rsplit("\n", 2)[0] + "\n")
    with pytest.raises(
        MarkerFileError, match=r"MOTION holds 36 values but Frames: 3 × 18 channels = 54"
    ):
        parse_bvh(bad)
    bad.write_text(text.replace("\t\t\t}\n\t\t}\n\t}\n}", "\t\t\t}\n\t\t}\n\t}\n"))
    with pytest.raises(MarkerFileError, match="unbalanced braces"):
        parse_bvh(bad)
    bad.write_text(text.replace("Xrotation Zrotation Yrotation", "Xrotation Zrotation Wrotation"))
    with pytest.raises(MarkerFileError, match=r"line 17: expected 3 channels"):
        parse_bvh(bad)
    bad.write_text("hello")
    with pytest.raises(MarkerFileError, match="HIERARCHY"):
        parse_bvh(bad)


def test_unit_warning_names_the_units_option(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="armtrack.limits.io.bvh"):
        read_markers(TINY, units="mm")
    assert "pass --units m" in caplog.text


def test_bad_units_list_cmu() -> None:
    with pytest.raises(MarkerFileError, match=r"--units: unknown length unit 'furlong'.*cmu"):
        read_markers(TINY, units="furlong")
