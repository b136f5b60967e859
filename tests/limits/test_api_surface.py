"""The public surface of ``limits``: a literal list of exported names, the dependency direction
(``limits`` never imports ``tracker``) and the doctests of the rotation/frame/chart modules."""

from __future__ import annotations

import doctest
import importlib
import subprocess
import sys

import pytest

from armtrack import limits
from armtrack.limits import io as limits_io

PUBLIC = {
    "as_unit_quaternion64",
    "REST_ROTATION",
    "JointLimitModel",
    "LimitsConfig",
    "ModelFileError",
    "ShoulderFrames",
    "__version__",
    "axis_angle_to_quaternion",
    "canonical_quaternion",
    "frames_from_markers",
    "geodesic_angle",
    "matrix_to_quaternion",
    "quaternion_angle",
    "quaternion_apply",
    "quaternion_conjugate",
    "quaternion_mean",
    "quaternion_multiply",
    "quaternion_to_axis_angle",
    "quaternion_to_matrix",
    "random_quaternion",
    "sign_consistent",
    "slerp",
    "thorax_frame",
}

PUBLIC_IO = {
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

# The modules this suite owns the tests of, with their literal __all__.
MODULE_ALL = {
    "armtrack.limits.rotations": {
        "REST_ROTATION",
        "as_unit_quaternion64",
        "axis_angle_to_quaternion",
        "canonical_quaternion",
        "compose_swing_twist",
        "decompose_swing_twist",
        "geodesic_angle",
        "matrix_to_quaternion",
        "quaternion_angle",
        "quaternion_apply",
        "quaternion_conjugate",
        "quaternion_mean",
        "quaternion_multiply",
        "quaternion_to_axis_angle",
        "quaternion_to_matrix",
        "random_quaternion",
        "sign_consistent",
        "slerp",
    },
    "armtrack.checks": {
        "as_float_tensor",
        "check_finite",
        "check_last_dims",
        "check_rotation_matrix",
        "check_unit_quaternion",
        "flatten_batch",
    },
    "armtrack.limits.frames": {
        "REST_ROTATION",
        "THORAX_MARKERS",
        "ShoulderFrames",
        "frames_from_markers",
        "mirror_markers",
        "thorax_frame",
    },
    "armtrack.limits.chart": {"CHARTS", "Chart"},
}


@pytest.mark.parametrize(
    ("module", "public"),
    [(limits, PUBLIC), (limits_io, PUBLIC_IO)],
    ids=["limits", "armtrack.limits.io"],
)
def test_public_names_do_not_disappear(module: object, public: set[str]) -> None:
    exported = set(module.__all__)  # type: ignore[attr-defined]
    missing = sorted(public - exported)
    assert not missing, f"{module.__name__}.__all__ lost public names: {missing}"  # type: ignore[attr-defined]
    unresolved = sorted(n for n in exported if not hasattr(module, n))
    assert not unresolved, f"{module.__name__}.__all__ names that do not exist: {unresolved}"  # type: ignore[attr-defined]
    assert len(module.__all__) == len(exported), "duplicates in __all__"  # type: ignore[attr-defined]


@pytest.mark.parametrize("name", sorted(MODULE_ALL))
def test_module_all(name: str) -> None:
    mod = importlib.import_module(name)
    assert set(mod.__all__) == MODULE_ALL[name], f"{name}.__all__ changed"
    assert all(hasattr(mod, n) for n in mod.__all__)


def test_reexports_are_the_same_objects() -> None:
    from armtrack.limits import frames, rotations

    for n in MODULE_ALL["armtrack.limits.rotations"]:
        assert getattr(limits, n) is getattr(rotations, n), n
    for n in ("REST_ROTATION", "ShoulderFrames", "frames_from_markers", "thorax_frame"):
        assert getattr(limits, n) is getattr(frames, n), n


def test_convention_stated_in_docstrings() -> None:
    """The quaternion order is written down where quaternions come and go."""
    assert "(w, x, y, z)" in (limits.__doc__ or "")
    from armtrack.limits import rotations

    assert "(w, x, y, z)" in (rotations.__doc__ or "")
    for n in (
        "canonical_quaternion",
        "quaternion_multiply",
        "quaternion_to_matrix",
        "matrix_to_quaternion",
    ):
        assert "(w, x, y, z)" in (getattr(rotations, n).__doc__ or ""), n


def test_limits_never_imports_tracker() -> None:
    """Every limits module, imported in a fresh interpreter, loads no tracker, OpenCV or open3d."""
    code = (
        "import sys, pkgutil, importlib, armtrack.limits\n"
        "for m in pkgutil.walk_packages(armtrack.limits.__path__, 'armtrack.limits.'):\n"
        "    importlib.import_module(m.name)\n"
        "bad = sorted(m for m in sys.modules if m.startswith('armtrack.tracker')\n"
        "             or m.split('.')[0] in ('cv2', 'open3d'))\n"
        "print(','.join(bad))\n"
        "sys.exit(1 if bad else 0)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, (
        f"limits imported tracker modules: {res.stdout.strip()} {res.stderr[-2000:]}"
    )


@pytest.mark.parametrize("name", ["armtrack.limits", *sorted(MODULE_ALL)])
def test_doctests_pass(name: str) -> None:
    """The examples in the docstrings run (also collected by ``pytest limits --doctest-modules``)."""
    mod = importlib.import_module(name)
    flags = doctest.NORMALIZE_WHITESPACE  # (pytest adds NUMBER; these examples need not)
    res = doctest.testmod(
        mod, optionflags=flags, extraglobs={"torch": importlib.import_module("torch")}
    )
    assert res.failed == 0, f"{name}: {res.failed} of {res.attempted} doctest examples failed"
    if name in ("armtrack.limits.rotations", "armtrack.checks", "armtrack.limits.frames"):
        assert res.attempted > 0, f"{name} lost its doctest examples"
