"""Joint-limit models and track configs as the tracker needs them: checked, loaded, resolved."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from armtrack.errors import InputError
from armtrack.tracker.fitting.fit_config import PRIOR_MODES, Prior

__all__ = [
    "TRACKED_JOINT",
    "TRACKED_REFERENCE",
    "TRACKED_SIDE",
    "ModelMismatchError",
    "check_limits_model",
    "check_prior",
    "load_limits_model",
    "make_tracker",
    "track_config",
]

log = logging.getLogger(__name__)

#: What the tracker needs of a joint-limit model: the right shoulder, in the ISB thorax frame.
TRACKED_JOINT, TRACKED_SIDE, TRACKED_REFERENCE = "shoulder", "right", "isb"


class ModelMismatchError(InputError):
    """A joint-limit model whose joint, side or reference frame does not fit the tracked arm."""


def check_limits_model(model: Any, source: str = "the limits model") -> None:
    """Refuse a model the tracker cannot use: it tracks the right shoulder, whose rotation it
    expresses in the ISB thorax frame; a lab-frame model would be queried with rotations in
    another frame and silently reject the true poses.

    Raises:
        ModelMismatchError: another joint, side or reference frame (the message says what to fit).
    """
    joint = getattr(model, "joint", TRACKED_JOINT)
    side = getattr(model, "side", TRACKED_SIDE)
    reference = getattr(model, "reference", TRACKED_REFERENCE)
    if joint != TRACKED_JOINT:
        raise ModelMismatchError(
            f"{source}: a model of the {joint} joint, but the tracker needs a shoulder model; "
            "fit one with `armtrack limits fit` on shoulder, elbow and wrist markers"
        )
    if side != TRACKED_SIDE:
        raise ModelMismatchError(
            f"{source}: a {side}-side model, but the tracker tracks the right arm; fit a "
            "right-side model (`armtrack limits fit --side right`)"
        )
    if reference != TRACKED_REFERENCE:
        raise ModelMismatchError(
            f"{source}: fitted in the {reference} reference frame, but the tracker needs the "
            "ISB thorax frame; fit a model from markers with the thorax landmarks IJ, PX, C7, T8 "
            "(map them with --markerset; `--set reference=isb` to insist)"
        )


def load_limits_model(path: str | Path) -> Any:
    """Load a joint-limit model file and :func:`check_limits_model` it.

    Raises:
        InputError: the file is missing or not a model; ModelMismatchError: it does not fit.
    """
    from armtrack.limits.model import JointLimitModel, ModelFileError

    p = Path(path)
    if not p.is_file():
        what = "is a folder" if p.is_dir() else "not found"
        raise InputError(f"{p}: limits model file {what}; fit one with `armtrack limits fit`")
    try:
        model = JointLimitModel.load(p)
    except ModelFileError as err:
        msg = str(err)
        raise InputError(msg if str(p) in msg else f"{p}: {msg}") from None
    except OSError as err:
        raise InputError(f"{p}: cannot read the model ({err.strerror or err})") from None
    check_limits_model(model, str(p))
    return model


def track_config(
    config: str | Path | Mapping[str, Any] | None = None,
    overrides: Sequence[str] = (),
    *,
    prior: str | None = None,
) -> Any:
    """The resolved :class:`TrackConfig`: ``config`` (a YAML file, a mapping or the defaults),
    then ``overrides`` (``KEY=VALUE``), then ``prior`` (``fit.prior``, one of :data:`~armtrack.tracker.fitting.fit_config.PRIOR_MODES`).

    Raises:
        InputError: a bad prior; armtrack.config.ConfigError: a bad file, key or value.
    """
    from armtrack.config import load_config
    from armtrack.tracker.fitting.sequence import TrackConfig

    over = list(overrides)
    if prior is not None:
        if prior not in PRIOR_MODES:
            raise InputError(f"prior: expected one of {', '.join(PRIOR_MODES)}, got {prior!r}")
        over.append(f"fit.prior={prior}")
    return load_config(TrackConfig, config, over)


def check_prior(prior: str, model: Any | None) -> None:
    """Raise :class:`InputError` when ``fit.prior`` needs a model and there is none."""
    if model is None and Prior(prior).uses_shoulder:
        raise InputError(
            f"fit.prior={prior} needs a joint-limit model (--limits MODEL.json); without one, "
            "use fit.prior=none or elbow (--no-limits)"
        )


def make_tracker(
    body: Any,
    fit_cfg: Any,
    model: Any | None = None,
    *,
    viewpoints_mm: np.ndarray | None = None,
    truth_init: tuple[np.ndarray, float] | None = None,
    source: str = "the limits model",
) -> Any:
    """A :class:`armtrack.tracker.fitting.sequence.SequenceTracker`, after checking the model
    (:func:`check_limits_model`) and that the prior has one (:func:`check_prior`).

    Raises:
        InputError: a model that does not fit, a prior without a model, ``init=truth`` without
            ``truth_init``.
    """
    from armtrack.tracker.fitting.sequence import SequenceTracker

    if model is not None:
        check_limits_model(model, source)
    check_prior(fit_cfg.prior, model)
    try:
        return SequenceTracker(
            body, fit_cfg, model, viewpoints_mm=viewpoints_mm, truth_init=truth_init
        )
    except ValueError as err:
        raise InputError(str(err)) from None
