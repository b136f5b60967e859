"""The kit as a researcher uses it: the example of ``armtrack.testing``'s docstring, word for
word, and the plugin's fixtures (found through the ``pytest11`` entry point, no conftest)."""

from __future__ import annotations

import pytest

from armtrack.testing import assert_no_backwards_elbows, assert_no_half_turns

pytest_plugins = ("pytester",)


def test_my_prior_fixes_the_trap(twist_trap, track_trap, shoulder_limits):
    # elevation 40°, 120° of straight-arm twist, then the elbow bends to 90°
    trap = twist_trap(elevation_deg=40, straight_twist_deg=120)
    poses = track_trap(trap, limits=shoulder_limits)
    assert_no_half_turns(poses, trap)
    assert_no_backwards_elbows(poses)


def test_the_example_is_the_docstrings() -> None:
    """The test above is the one ``armtrack.testing``'s docstring shows."""
    import inspect

    import armtrack.testing

    src = inspect.getsource(test_my_prior_fixes_the_trap)
    doc = inspect.cleandoc(armtrack.testing.__doc__ or "")
    shown = "\n".join(line.removeprefix("    ") for line in doc.splitlines())
    assert src.strip() in shown


def test_fixtures_come_from_the_entry_point(pytester: pytest.Pytester) -> None:
    """A fresh test folder with no conftest gets the fixtures: ``twist_trap`` is the factory,
    ``track_trap`` tracks (two frames, priors off: no model fitted) and returns one pose per
    frame, warm from the truth on the first."""
    pytester.makepyfile(
        """
        from armtrack.testing import trap_clouds

        def test_kit(twist_trap, track_trap):
            trap = twist_trap(frames=4)
            assert trap.n_frames == 4
            poses = track_trap(trap, use_limits=False, clouds=trap_clouds(trap)[:2])
            assert [(p.frame, p.init) for p in poses] == [(0, "warm"), (1, "warm")]
        """
    )
    res = pytester.runpytest("-p", "no:cacheprovider", "-q")
    res.assert_outcomes(passed=1)


def test_track_trap_from_a_search_and_with_overrides(track_trap, twist_trap) -> None:
    """``start="search"`` runs the tracker's whole-body search on the first frame (as on real
    data); config overrides reach the tracker (``max_points``)."""
    from armtrack.testing import trap_clouds

    trap = twist_trap(frames=4)
    poses = track_trap(
        trap, use_limits=False, start="search", clouds=trap_clouds(trap)[:1], max_points=300
    )
    assert [(p.frame, p.init, p.status) for p in poses] == [(0, "search", "ok")]
    assert poses[0].n_points <= 300
    with pytest.raises(ValueError, match="start: expected 'truth' or 'search'"):
        track_trap(trap, use_limits=False, start="guess")
