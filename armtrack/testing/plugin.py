"""The kit's pytest plugin (entry point ``pytest11: armtrack``): fixtures for twist-trap tests.

Installed with armtrack, so every test session of an environment with armtrack has them:

* ``shoulder_limits`` (session): a quick right-shoulder model of the default synthetic subject
  (:func:`armtrack.testing.tracking.quick_shoulder_limits`, a few seconds, fitted once);
* ``twist_trap``: the factory :func:`armtrack.testing.traps.twist_trap`;
* ``track_trap``: the factory :func:`armtrack.testing.tracking.track_trap` with ``limits``
  defaulting to ``shoulder_limits`` (fitted only when a test tracks with the priors on and
  passes no model).

Importing this module is cheap: the fixtures import the tracker when first used.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

__all__ = ["shoulder_limits", "track_trap", "twist_trap"]


@pytest.fixture(scope="session")
def shoulder_limits() -> Any:
    """A quick right-shoulder :class:`armtrack.limits.model.JointLimitModel` of the default
    synthetic subject, shared by the session (nothing may modify it)."""
    from armtrack.testing.tracking import quick_shoulder_limits

    return quick_shoulder_limits()


@pytest.fixture
def twist_trap() -> Callable[..., Any]:
    """:func:`armtrack.testing.traps.twist_trap`: call it with the trap's parameters."""
    from armtrack.testing import traps

    return traps.twist_trap


@pytest.fixture
def track_trap(request: pytest.FixtureRequest) -> Callable[..., list[Any]]:
    """:func:`armtrack.testing.tracking.track_trap`, ``limits`` defaulting to the
    ``shoulder_limits`` fixture: ``track_trap(trap, use_limits=True, **track_overrides)``."""
    from armtrack.testing import tracking

    def run(trap: Any, limits: Any | None = None, **kw: Any) -> list[Any]:
        if limits is None and kw.get("use_limits", True):
            limits = request.getfixturevalue("shoulder_limits")
        return tracking.track_trap(trap, limits, **kw)

    return run
