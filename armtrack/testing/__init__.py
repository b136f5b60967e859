"""A testing kit for researchers: do joint limits fix the upper-body tracker's twist trap?

With the elbow straight, the upper arm's twist cannot be seen; when the elbow bends again, a
tracker that lost the twist explains the arm half-turned with the elbow bent backwards. The kit
builds that trap, tracks it, and checks the result with the project's metric definitions:

* :mod:`armtrack.testing.traps` — :func:`twist_trap` (the true motion, sizes and truth),
  :func:`trap_clouds` (fast clouds from the tracker model's own surface),
  :func:`trap_scene_mapping` (the same motion as a scene to render as images);
* :mod:`armtrack.testing.assertions` — :func:`assert_no_half_turns`,
  :func:`assert_no_backwards_elbows`, :func:`assert_twist_within`, :func:`assert_mpjpe_below`;
* :mod:`armtrack.testing.tracking` — :func:`track_trap` (the tracker on a trap, true sizes, a
  small config) and :func:`quick_shoulder_limits`;
* :mod:`armtrack.testing.plugin` — pytest fixtures ``shoulder_limits``, ``twist_trap`` and
  ``track_trap``, registered as the ``pytest11`` entry point ``armtrack`` (no conftest needed).

A test that a prior fixes the trap (pass your own right-shoulder ``JointLimitModel`` as
``limits``; ``shoulder_limits`` is the kit's quick model of the default synthetic subject)::

    from armtrack.testing import assert_no_backwards_elbows, assert_no_half_turns


    def test_my_prior_fixes_the_trap(twist_trap, track_trap, shoulder_limits):
        # elevation 40°, 120° of straight-arm twist, then the elbow bends to 90°
        trap = twist_trap(elevation_deg=40, straight_twist_deg=120)
        poses = track_trap(trap, limits=shoulder_limits)
        assert_no_half_turns(poses, trap)
        assert_no_backwards_elbows(poses)

Importing this package is cheap (the names load on first use), so the plugin costs a test
session nothing until a fixture is used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from armtrack.testing.assertions import (
        as_track,
        assert_mpjpe_below,
        assert_no_backwards_elbows,
        assert_no_half_turns,
        assert_twist_within,
    )
    from armtrack.testing.tracking import quick_shoulder_limits, quick_track_config, track_trap
    from armtrack.testing.traps import (
        DEFAULT_CAMERAS_MM,
        DEFAULT_IJ_MM,
        TwistTrap,
        trap_clouds,
        trap_scene_mapping,
        twist_trap,
    )

__all__ = [
    "DEFAULT_CAMERAS_MM",
    "DEFAULT_IJ_MM",
    "TwistTrap",
    "as_track",
    "assert_mpjpe_below",
    "assert_no_backwards_elbows",
    "assert_no_half_turns",
    "assert_twist_within",
    "quick_shoulder_limits",
    "quick_track_config",
    "track_trap",
    "trap_clouds",
    "trap_scene_mapping",
    "twist_trap",
]

#: Public name → the submodule that defines it.
_HOME = {
    **dict.fromkeys(
        ("DEFAULT_CAMERAS_MM", "DEFAULT_IJ_MM", "TwistTrap", "trap_clouds", "trap_scene_mapping",
         "twist_trap"),
        "traps",
    ),
    **dict.fromkeys(
        ("as_track", "assert_mpjpe_below", "assert_no_backwards_elbows", "assert_no_half_turns",
         "assert_twist_within"),
        "assertions",
    ),
    **dict.fromkeys(("quick_shoulder_limits", "quick_track_config", "track_trap"), "tracking"),
}  # fmt: skip


def __getattr__(name: str) -> Any:
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module 'armtrack.testing' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"armtrack.testing.{home}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
