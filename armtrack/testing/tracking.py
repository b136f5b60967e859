"""Tracking a twist trap quickly: a small tracker config, a quick shoulder model, one call.

:func:`track_trap` runs :class:`armtrack.tracker.fitting.upper_track.UpperBodyTracker` (what
:func:`~armtrack.tracker.fitting.upper_track.track_upper_clouds` steps) on :func:`trap_clouds`
with the trap's **true body sizes**: the kit tests the joint-limit prior, not the size
calibration (:mod:`armtrack.tracker.fitting.upper_calibrate` has its own tests), so a size error
cannot hide or cause a half turn. The config is the tracker's default made small
(:func:`quick_track_config`: 500 points a frame, ``search_keep=2``); the priors, the starts near
a straight elbow and the judging are the tracker's own.

The start of the first frame (``start``):

* ``"truth"`` (default, a test convenience): frame 0 is warm-started from its own true pose, as
  if the tracker had followed the arm until then; every later frame is the tracker's work. The
  trap's premise is then exact: the tracker enters the straight phase holding the true twist
  ``τ₀`` and must find ``τ₀ + Δ`` when the elbow bends. It also saves the search (seconds).
* ``"search"``: the tracker's whole-body search, as on real data. On a straight arm the search
  cannot see the twist either, so the twist it enters the trap with, and the size of the trap,
  are its own choice.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch

from armtrack.testing.traps import TwistTrap, trap_clouds

__all__ = ["quick_shoulder_limits", "quick_track_config", "track_trap"]


def quick_shoulder_limits(n_samples: int = 5000, steps: int = 120, seed: int = 0) -> Any:
    """A right-shoulder :class:`armtrack.limits.model.JointLimitModel` of the default
    :class:`armtrack.limits.synth.SyntheticSubject`: a short guided fit (no refinement) on
    ``n_samples`` valid orientations drawn with ``seed``, as ``benchmarks/bench_upper_track.py``
    fits it (a few seconds)."""
    from armtrack.limits.model import JointLimitModel
    from armtrack.limits.synth import SyntheticSubject

    q = SyntheticSubject().sample_valid(n_samples, torch.Generator().manual_seed(seed))
    return JointLimitModel.fit(q, {"guided": {"steps": steps, "refine_rounds": 0}})


def quick_track_config(use_limits: bool = True, **overrides: Any) -> Any:
    """The tracker's default :class:`~armtrack.tracker.fitting.upper_track.UpperTrackConfig`
    with ``max_points=500``, ``search_keep=2`` and ``fit.use_limits=use_limits``; ``overrides``
    are more of its fields (``fit=`` an :class:`UpperFitConfig`, whose ``use_limits`` is still
    set to ``use_limits``).

    Raises:
        ValueError: an unknown field or an impossible value (pydantic's ``ValidationError``,
            naming the field).
    """
    from armtrack.tracker.fitting.upper_objective import UpperFitConfig
    from armtrack.tracker.fitting.upper_track import UpperTrackConfig

    fit = overrides.pop("fit", None) or UpperFitConfig()
    kw: dict[str, Any] = {"max_points": 500, "search_keep": 2, **overrides}
    return UpperTrackConfig(fit=dataclasses.replace(fit, use_limits=use_limits), **kw)


def track_trap(
    trap: TwistTrap,
    limits: Any | None = None,
    *,
    use_limits: bool = True,
    start: Literal["truth", "search"] = "truth",
    clouds: Sequence[tuple[int, np.ndarray]] | None = None,
    **track_overrides: Any,
) -> list[Any]:
    """Track the trap's clouds (module docstring) and return one
    :class:`~armtrack.tracker.fitting.upper_track.UpperFramePose` per frame.

    Args:
        trap: the trap (:func:`armtrack.testing.traps.twist_trap`).
        limits: the right-shoulder joint-limit model; required with ``use_limits``.
        use_limits: the tracker's priors on (``fit.use_limits``).
        start: how frame 0 starts: ``"truth"`` or ``"search"`` (module docstring).
        clouds: the clouds to track (default :func:`trap_clouds` of ``trap``).
        track_overrides: fields of the tracker's config (:func:`quick_track_config`).

    Raises:
        ValueError: ``use_limits`` without ``limits``, or an unknown ``start``.
    """
    from armtrack.tracker.fitting.upper_track import UpperBodyTracker, track_upper_clouds

    if start not in ("truth", "search"):
        raise ValueError(f"start: expected 'truth' or 'search', got {start!r}")
    cfg = quick_track_config(use_limits, **track_overrides)
    cl = trap_clouds(trap) if clouds is None else list(clouds)
    view = trap.cameras_mm
    if start == "search" or not cl:
        return track_upper_clouds(cl, trap.sizes, cfg, limits, viewpoints_mm=view)
    first = int(cl[0][0])
    if first not in trap.frames:
        raise ValueError(
            f"clouds: expected frames of the trap (0…{trap.n_frames - 1}), got {first}"
        )
    # track_upper_clouds stepped by hand, its tracker holding frame 0's truth as the last pose
    tracker = UpperBodyTracker(trap.sizes, cfg, limits, viewpoints_mm=view)
    tracker.last = trap.params[trap.frames.index(first)].detach()
    tracker.need_search = False
    return [tracker.step(frame, pts) for frame, pts in cl]
