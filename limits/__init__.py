"""armtrack.limits — joint limits for ball-and-socket joints from motion capture.

The method of Herda, Urtasun, Fua and Hanson ("An Automatic Method for Determining Quaternion
Field Boundaries for Ball-and-Socket Joint Limits"): range-of-motion markers → shoulder frames →
a sign-consistent quaternion field → boundary points → an implicit surface of blobby spherical
primitives, which answers whether an orientation is humanly possible, how far it is from the
boundary, a differentiable penalty and a nearby valid orientation (``project``).

Quaternions are (w, x, y, z), real part first, shape ``(..., 4)``; ``q`` and ``-q`` are the same
rotation and every query answers the same for both.

Dependencies: the maths use torch and numpy, kornia (rotation conversions), scipy (k-d trees of
the clamp and the baselines, ``Rotation`` in the synthetic trials) and pydantic (configs, through
:mod:`armtrack.config`); the file readers (``armtrack.limits.io``) add PyYAML and, for C3D files
only, ezc3d; the CLI layer (``armtrack.limits.cli``) adds typer and rich. No module of this package
imports ``armtrack.tracker``, OpenCV or open3d.
"""

import importlib
from typing import TYPE_CHECKING, Any

#: Public name → the submodule defining it; imported on first use (PEP 562), so that
#: ``import armtrack.limits.cli`` (and ``armtrack --help``) does not pay for torch.
_LAZY = {
    **dict.fromkeys(
        ("REST_ROTATION", "ShoulderFrames", "frames_from_markers", "thorax_frame"), "frames"
    ),
    **dict.fromkeys(("JointLimitModel", "LimitsConfig", "ModelFileError"), "model"),
    **dict.fromkeys(
        (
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
        ),
        "rotations",
    ),
}

if TYPE_CHECKING:  # for type checkers and IDEs: the same names, imported eagerly
    from armtrack.limits.frames import (
        REST_ROTATION,
        ShoulderFrames,
        frames_from_markers,
        thorax_frame,
    )
    from armtrack.limits.model import JointLimitModel, LimitsConfig, ModelFileError
    from armtrack.limits.rotations import (
        as_unit_quaternion64,
        axis_angle_to_quaternion,
        canonical_quaternion,
        compose_swing_twist,
        decompose_swing_twist,
        geodesic_angle,
        matrix_to_quaternion,
        quaternion_angle,
        quaternion_apply,
        quaternion_conjugate,
        quaternion_mean,
        quaternion_multiply,
        quaternion_to_axis_angle,
        quaternion_to_matrix,
        random_quaternion,
        sign_consistent,
        slerp,
    )


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'armtrack.limits' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__version__ = "0.1.0"

__all__ = [
    "REST_ROTATION",
    "JointLimitModel",
    "LimitsConfig",
    "ModelFileError",
    "ShoulderFrames",
    "__version__",
    "as_unit_quaternion64",
    "axis_angle_to_quaternion",
    "canonical_quaternion",
    "compose_swing_twist",
    "decompose_swing_twist",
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
]
