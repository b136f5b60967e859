"""Which shoulder prior an upper-body run uses, and body sizes shared by the runs of a scene.

:func:`run_prior` turns ``UpperRunConfig.prior`` into the object the fit calls
(:mod:`armtrack.tracker.fitting.shoulder_prior`); :func:`shared_sizes` calibrates a scene's body
sizes once for every setting of a batch, so that a prior study compares priors on the same sizes.
Nothing here reads ground truth.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from armtrack.errors import InputError

__all__ = ["calibration_config", "run_prior", "shared_sizes"]

log = logging.getLogger(__name__)

#: Format tag of :func:`shared_sizes`' file.
SHARED_SIZES_FORMAT = "armtrack-shared-sizes"


def run_prior(cfg: Any, limits: Any | None, prior_quaternions: Any | None) -> tuple[Any, Any]:
    """``(run config, prior)`` for ``cfg.prior`` (an ``UpperRunConfig``): the config with
    ``track.fit.shoulder_prior`` off for ``none``, and the prior the fit calls (``limits`` for
    ``given``; a baseline fitted on ``prior_quaternions (n, 4)`` for ``box`` / ``cone`` / ``nn`` /
    ``paper``, seeded by the given model's seed).

    Raises:
        InputError: a baseline asked for without ``prior_quaternions``.
    """
    from armtrack.tracker.fitting.shoulder_prior import fit_shoulder_prior

    kind = cfg.prior
    if not cfg.track.fit.use_limits or kind == "given":
        return cfg, limits
    if kind == "none":
        fit = dataclasses.replace(cfg.track.fit, shoulder_prior=False)
        return dataclasses.replace(cfg, track=dataclasses.replace(cfg.track, fit=fit)), None
    if prior_quaternions is None:
        raise InputError(
            f"prior: {kind!r} is fitted on the range-of-motion quaternions of the given model, "
            "and none were passed; run it from a batch with a limits: subject, or use prior: "
            "given / none"
        )
    seed = int(getattr(limits, "provenance", {}).get("config", {}).get("seed", 0) or 0)
    prior = fit_shoulder_prior(kind, prior_quaternions, seed=seed)
    log.info("shoulder prior %s fitted on %d quaternions", kind, len(prior_quaternions))
    return cfg, prior


def calibration_config(cfg: Any, with_model: bool) -> Any:
    """The run config a shared calibration runs with: ``cfg`` with every prior on (when there is
    a model) and the given model as the prior, whatever the calling setting."""
    fit = dataclasses.replace(cfg.track.fit, use_limits=with_model, shoulder_prior=True)
    return dataclasses.replace(cfg, track=dataclasses.replace(cfg.track, fit=fit), prior="given")


def _key(cfg: Any, limits: Any | None, frames: Sequence[int]) -> dict[str, Any]:
    from armtrack.config import config_to_dict

    return {
        "frames": [int(f) for f in frames],
        "calibration": config_to_dict(cfg.calibration),
        "track": config_to_dict(cfg.track),
        # the model's fit settings and inputs (by checksum), not when or where it was written
        "limits": None
        if limits is None
        else {k: getattr(limits, "provenance", {}).get(k) for k in ("config", "read_options")}
        | {
            "inputs": [i.get("sha256") for i in getattr(limits, "provenance", {}).get("inputs", [])]
        },
    }


def shared_sizes(
    path: Path,
    clouds: Sequence[tuple[int, np.ndarray]],
    cfg: Any,
    limits: Any | None,
    viewpoints: np.ndarray,
) -> tuple[Any, Any | None]:
    """``(sizes, calibration or None)``: the sizes in ``path`` when it holds them for the same
    frames and settings, else calibrated here and written there (under a lock, so a second
    worker on the same scene waits for the first instead of calibrating too).

    The calibration runs with ``limits`` and every prior on (``track.fit.use_limits`` and
    ``shoulder_prior`` true), whatever the calling run's setting: the sizes belong to the scene,
    and each setting then differs from the others only in its per-frame prior.
    """
    from armtrack.config import config_to_dict, load_config
    from armtrack.fileio import write_json
    from armtrack.tracker.fitting.upper_body import UpperBodySizes
    from armtrack.tracker.fitting.upper_calibrate import calibrate_sizes

    calib_cfg = calibration_config(cfg, limits is not None)
    key = _key(calib_cfg, limits, [f for f, _ in clouds])
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.is_file():
            try:
                doc = json.loads(path.read_text(encoding="utf-8"))
                if doc.get("format") == SHARED_SIZES_FORMAT and doc.get("key") == json.loads(
                    json.dumps(key)
                ):
                    return load_config(UpperBodySizes, doc["sizes"]), None
                log.warning("%s: made with other frames or settings; calibrating again", path)
            except (ValueError, KeyError, TypeError) as err:
                log.warning("%s: unreadable (%s); calibrating again", path, err)
        calib = calibrate_sizes(
            clouds, calib_cfg.track, cfg.calibration, limits, viewpoints_mm=viewpoints
        )
        write_json(
            path,
            {
                "format": SHARED_SIZES_FORMAT,
                "version": 1,
                "key": key,
                "sizes": config_to_dict(calib.sizes),
                "calibration": calib.to_dict(),
            },
        )
    return calib.sizes, calib
