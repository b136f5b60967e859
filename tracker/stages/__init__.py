"""The stages of tracking as plain functions: render, clouds, track, compare, and the demo chain.

Every caller — the ``armtrack`` commands, the batch tasks, the demo, the service sessions and the
benchmarks — goes through these, so a scene is rendered, a model checked and a scene tracked the
same way everywhere. Inputs are paths, config dataclasses and a loaded joint-limit model (or
``None``); anything a user can get wrong raises :class:`armtrack.errors.InputError` (or a
subclass) with one line naming the problem and the fix, never ``SystemExit``.

Outputs never look complete before they are: :func:`track_scene` and
:func:`compare_with_without_limits` write into a hidden ``.NAME.partial-*`` folder beside the
output and move the files into place only on success (nothing is created on failure);
:func:`compute_clouds` writes each cloud to a temporary file renamed into place, and its
``stereo_config.yaml`` and ``quality.json`` only at the end, when some cloud exists.

Data flow: scene file → :func:`render_scene_file` → scene folder → :func:`compute_clouds` →
clouds → :func:`track_scene` (poses, metrics, figures). :func:`compare_with_without_limits`
tracks one scene with and without the priors. The upper body (thorax and both arms, sizes
calibrated, from images alone): :func:`track_upper_scene` and
:func:`compare_upper_with_without_limits` (:mod:`.upper_track`). :func:`run_limits_demo`,
:func:`run_track_demo` and :func:`run_upper_demo` are ``armtrack demo``. Models: :func:`load_limits_model` and
:func:`check_limits_model` refuse a model whose joint, side or reference frame does not fit the
tracked arm; :func:`make_tracker` builds a checked per-frame tracker (the service's sessions).

Modules: :mod:`.models` (models, configs, trackers), :mod:`.scenes` (render, clouds),
:mod:`.track` (track, compare; the single arm), :mod:`.upper_track` (the upper body), :mod:`.demo` (the demo chain), :mod:`._folders` (partial
folders, scene-folder checks).
"""

from armtrack.tracker.stages.demo import (
    QUICK_FIT,
    run_limits_demo,
    run_track_demo,
    run_upper_demo,
)
from armtrack.tracker.stages.models import (
    ModelMismatchError,
    check_limits_model,
    check_prior,
    load_limits_model,
    make_tracker,
    track_config,
)
from armtrack.tracker.stages.scenes import CloudsRun, compute_clouds, render_scene_file
from armtrack.tracker.stages.track import TrackRun, compare_with_without_limits, track_scene
from armtrack.tracker.stages.upper_track import (
    UpperRunConfig,
    UpperTrackRun,
    compare_upper_with_without_limits,
    load_upper_run_config,
    track_upper_scene,
)

__all__ = [
    "QUICK_FIT",
    "CloudsRun",
    "ModelMismatchError",
    "TrackRun",
    "UpperRunConfig",
    "UpperTrackRun",
    "check_limits_model",
    "check_prior",
    "compare_upper_with_without_limits",
    "compare_with_without_limits",
    "compute_clouds",
    "load_limits_model",
    "load_upper_run_config",
    "make_tracker",
    "render_scene_file",
    "run_limits_demo",
    "run_track_demo",
    "run_upper_demo",
    "track_config",
    "track_scene",
    "track_upper_scene",
]
