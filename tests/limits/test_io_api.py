"""The public surface of limits_io: a test that fails when a public name disappears."""

from __future__ import annotations

from armtrack.limits import io as limits_io

PUBLIC = {
    "BUILTIN_MARKERSETS",
    "OUR_MARKERS",
    "QUATERNION_HEADER",
    "BvhSkeleton",
    "LabelledPoints",
    "MarkerData",
    "MarkerFileError",
    "MarkerSet",
    "Poses",
    "apply_markerset",
    "bvh_forward_kinematics",
    "load_markerset",
    "parse_bvh",
    "read_bvh_markers",
    "read_bvh_points",
    "read_c3d_points",
    "read_markers",
    "read_markers_csv",
    "read_poses",
    "read_trc_points",
    "write_markers_csv",
    "write_rows_csv",
}


def test_public_names() -> None:
    assert set(limits_io.__all__) == PUBLIC
    for name in PUBLIC:
        assert getattr(limits_io, name) is not None


def test_marker_file_error_is_value_error() -> None:
    assert issubclass(limits_io.MarkerFileError, ValueError)


def test_our_markers_match_frames() -> None:
    from armtrack.limits import frames

    assert limits_io.OUR_MARKERS[:3] == frames.REQUIRED_MARKERS
    assert set(frames.THORAX_MARKERS) <= set(limits_io.OUR_MARKERS)
