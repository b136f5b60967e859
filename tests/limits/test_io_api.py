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


def test_marker_file_error_is_an_input_error() -> None:
    from armtrack.errors import InputError

    assert issubclass(limits_io.MarkerFileError, InputError)


def test_io_modules_import_no_cycle() -> None:
    """Module-level and function-level imports between limits/io modules form no cycle."""
    import ast
    from pathlib import Path

    folder = Path(limits_io.__file__).parent
    graph: dict[str, set[str]] = {}
    for f in folder.glob("*.py"):
        if f.name == "__init__.py":
            continue
        deps = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                prefix = "armtrack.limits.io."
                if node.module.startswith(prefix):
                    deps.add(node.module[len(prefix) :])
        graph[f.stem] = deps

    def reaches(start: str, goal: str, seen: set[str]) -> bool:
        for d in graph.get(start, ()):
            if d == goal or (d not in seen and reaches(d, goal, seen | {d})):
                return True
        return False

    cycles = [m for m in graph if reaches(m, m, {m})]
    assert not cycles, f"import cycles through {cycles}: {graph}"
