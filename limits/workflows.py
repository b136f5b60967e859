"""The joint-limits workflows: fit from files, check a file, evaluate, write a synthetic subject.

Plain functions with typed inputs that return plain data; the ``armtrack limits`` commands,
``armtrack demo``, the batch runner and the benchmarks all call these. Every mistake a user can
make raises an :class:`armtrack.errors.InputError` (or a subclass: ``ConfigError``,
``MarkerFileError``, ``ModelFileError``) whose message names the problem and the fix; nothing
here prints, prompts or exits. Progress is reported through an optional callback
(:class:`armtrack.limits.field_fit.FitProgress`); showing it is the CLI's business.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from armtrack.errors import InputError

if TYPE_CHECKING:  # heavy imports happen inside the functions
    import torch

    from armtrack.limits.field_fit import ProgressCallback
    from armtrack.limits.io.preprocess import Preprocessing
    from armtrack.limits.model import JointLimitModel, LimitsConfig
    from armtrack.limits.synth import SubjectROM

__all__ = [
    "BASELINE_ROWS",
    "CHECK_HEADER",
    "METHODS",
    "MIN_FRAMES",
    "MODEL_ROW",
    "check_file",
    "check_summary",
    "evaluate_model",
    "fit_files",
    "limits_config",
    "require_input_file",
    "require_output_file",
    "subject_rom",
    "synth_subject",
    "trial_quaternions",
]

log = logging.getLogger(__name__)

#: Columns of a check's result table (:func:`check_file`'s rows).
CHECK_HEADER = ("frame", "valid", "field", "distance_deg", "reason")

#: Fewest usable frames a model is fitted on (``JointLimitModel.fit`` refuses fewer).
MIN_FRAMES = 50

#: Fit methods of :class:`armtrack.limits.LimitsConfig`.
METHODS = ("paper", "guided")

#: Model names of :func:`evaluate_model`'s rows, in table order.
MODEL_ROW = "model"
BASELINE_ROWS = ("euler_box", "swing_twist_cone", "nearest_neighbour")

Side = Literal["right", "left"]


# ---------------------------------------------------------------------------------- checks first


def require_input_file(path: str | Path, what: str) -> Path:
    """``path`` as a :class:`Path` if it is an existing file, else an :class:`InputError`."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: {what} not found; check the path")
    if p.is_dir():
        raise InputError(f"{p}: is a folder, expected a {what}")
    return p


def require_output_file(path: str | Path, what: str, example: str) -> Path:
    """``path`` as a :class:`Path` if a file can be written there, else an :class:`InputError`.

    Checked before any work, so a wrong ``-o`` costs nothing and writes nothing.

    Args:
        path: where the output goes.
        what: the output, for the message (``"result CSV"``).
        example: a file name to suggest inside the folder when ``path`` is one.
    """
    p = Path(path)
    if p.is_dir():
        raise InputError(
            f"{p}: is a folder, but the {what} is a file; give a file path, e.g. -o {p / example}"
        )
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise InputError(f"{p}: {parent} is a file, not a folder; choose another path")
            break
    return p


def limits_config(
    config: str | Path | None = None,
    overrides: Sequence[str] = (),
    method: str | None = None,
) -> LimitsConfig:
    """The fit's settings: a YAML file (default: the built-in defaults), ``KEY=VALUE`` overrides
    and, last, ``method``.

    Raises:
        InputError: an unknown method; ConfigError: a bad file, key or value.
    """
    from armtrack.config import load_config
    from armtrack.limits.model import LimitsConfig

    if method is not None and method not in METHODS:
        raise InputError(f"--method: expected 'paper' or 'guided', got {method!r}")
    sets = list(overrides or [])
    if method is not None:
        sets.append(f"method={method}")
    return load_config(LimitsConfig, config, sets)


def _check_side(side: str) -> Side:
    if side not in ("right", "left"):
        raise InputError(f"--side: expected 'right' or 'left', got {side!r}")
    return side  # type: ignore[return-value]


def model_min_flexion(model: JointLimitModel) -> float:
    """The elbow-flexion threshold (degrees) the model was fitted with (20 if unrecorded); for a
    hip model the knee-flexion threshold (10 if unrecorded)."""
    cfg = model.provenance.get("config", {})
    key, default = (
        ("min_knee_flexion_deg", 10.0) if model.joint == "hip" else ("min_elbow_flexion_deg", 20.0)
    )
    try:
        return float(cfg.get(key, default))
    except (TypeError, ValueError, AttributeError):
        return 20.0


# ------------------------------------------------------------------------------------------- fit


def fit_files(
    inputs: Sequence[str | Path],
    *,
    config: LimitsConfig | None = None,
    markerset: str | None = None,
    units: str | None = None,
    side: str = "right",
    joint: str | None = None,
    progress: ProgressCallback | None = None,
    preprocessing: Preprocessing | None = None,
    bvh_joint: str | None = None,
) -> JointLimitModel:
    """Read marker files, compute the joint's frames of each, and fit one model on all of them.

    Args:
        inputs: marker files (``.csv``, ``.c3d``, ``.trc``, ``.bvh``); their frames are pooled.
        config: the fit's settings (default :class:`armtrack.limits.LimitsConfig`).
        markerset, units, side: how to read the files (see :func:`armtrack.limits.io.read_markers`).
        joint: ``"shoulder"`` (default) or ``"hip"`` (:mod:`armtrack.limits.joints`); another
            name is the BVH shoulder joint, as ``bvh_joint``.
        bvh_joint: BVH only: the joint at the top of the chain (``RightShoulder``, ``RightHip``).
        progress: called once per fitting round with a :class:`armtrack.limits.field_fit.FitProgress`
            (the fitted model is the same with or without it).
        preprocessing: dropout check, gap filling, low-pass and functional centre applied to each
            file's markers (:mod:`armtrack.limits.io.preprocess`; default: the dropout check only).
            Frames with a dropout are left out and counted as ``"marker dropout (...)"``.

    Returns:
        The fitted model; ``fit_report["frames"]`` has frames in / used / dropped by reason (all
        inputs together) and ``fit_report["inputs"]`` the same per input; the provenance records
        each input's path and SHA-256 and the reading options.

    Raises:
        InputError: unreadable input, no or too few usable frames, inputs in different reference
            frames (every message names the file and the fix).
    """
    import torch

    from armtrack.fileio import sha256_file
    from armtrack.limits.io.preprocess import Preprocessing, read_session_frames
    from armtrack.limits.joints import resolve_joint
    from armtrack.limits.model import JointLimitModel, LimitsConfig

    cfg = config if config is not None else LimitsConfig()
    if not inputs:
        raise InputError("no input files; pass one or more marker files (.csv, .c3d, .trc, .bvh)")
    side_ = _check_side(side)
    anatomical, bvh_joint = resolve_joint(joint, bvh_joint)
    paths = [require_input_file(p, "input file") for p in inputs]
    pre = preprocessing if preprocessing is not None else Preprocessing()
    pre.check()
    quats, per_input, refs = [], [], {}
    total: dict[str, Any] = {"frames": 0, "used": 0, "dropped": 0, "dropped_by_reason": {}}
    for path in paths:
        if anatomical == "hip":
            frames, data, rep = _hip_session_frames(path, cfg, markerset, units, side_, bvh_joint)
        else:
            frames, data, rep = read_session_frames(
                path,
                markerset=markerset,
                units=units,
                joint=bvh_joint,
                side=side_,
                reference=cfg.reference,
                min_elbow_flexion_deg=cfg.min_elbow_flexion_deg,
                preprocessing=pre,
            )
        refs[str(path)] = frames.reference
        quats.append(frames.quaternions)
        per_input.append(
            {
                "path": str(path),
                "sha256": sha256_file(path),
                "frames": rep["frames"],
                "used": rep["used"],
                "dropped_by_reason": rep["dropped_by_reason"],
                "reference": frames.reference,
                "source_units": data.source_units,
                "labels": data.labels,
                "preprocessing": rep["preprocessing"],
            }
        )
        total["frames"] += rep["frames"]
        total["used"] += rep["used"]
        total["dropped"] += rep["dropped"]
        for k, v in rep["dropped_by_reason"].items():  # type: ignore[union-attr]
            total["dropped_by_reason"][k] = total["dropped_by_reason"].get(k, 0) + v
    if len(set(refs.values())) > 1:
        which = ", ".join(f"{Path(p).name}: {r}" for p, r in refs.items())
        raise InputError(
            f"the inputs use different reference frames ({which}); a model needs one — pass "
            f"--set reference=lab to use the lab axes for all, or fit the files separately"
        )
    reference = next(iter(refs.values()))
    n_used = int(total["used"])
    names = ", ".join(Path(p).name for p in refs)
    if n_used < MIN_FRAMES:
        drops = "; ".join(f"{v} {k}" for k, v in total["dropped_by_reason"].items()) or "none"
        raise InputError(
            f"too few usable frames to fit a model: {n_used} of {total['frames']} in {names} "
            f"(need at least {MIN_FRAMES}; dropped: {drops}); record longer range-of-motion "
            f"trials or add more input files"
        )
    total["reference"], total["side"] = reference, side_
    q = torch.cat(quats)
    return JointLimitModel.fit(
        q,
        cfg,
        side=side_,
        reference=reference,
        joint=anatomical,
        provenance={
            "command": "armtrack limits fit",
            "inputs": [{"path": p["path"], "sha256": p["sha256"]} for p in per_input],
            "read_options": {
                "markerset": markerset,
                "units": units,
                "joint": joint if anatomical == "shoulder" else anatomical,
                **({} if anatomical == "shoulder" else {"bvh_joint": bvh_joint}),
                "side": side_,
                "preprocessing": pre.to_dict() if anatomical == "shoulder" else None,
            },
        },
        extra_report={"frames": total, "inputs": per_input},
        progress=progress,
    )


def _hip_session_frames(
    path: Path,
    cfg: LimitsConfig,
    markerset: str | None,
    units: str | None,
    side: Side,
    bvh_joint: str | None,
) -> tuple[Any, Any, dict[str, Any]]:
    """A file's hip frames, the markers as read, and the frames' report (no preprocessing: the
    dropout checks and functional centres of :mod:`armtrack.limits.io.preprocess` are the arm's)."""
    from armtrack.limits.io import read_markers
    from armtrack.limits.joints import joint_frames, joint_reading

    how = joint_reading(path, "hip", markerset=markerset, side=side, bvh_joint=bvh_joint)
    data = read_markers(path, units=units, side=side, **how)
    try:
        frames = joint_frames(
            "hip",
            data.markers,
            side=side,
            reference=cfg.reference,
            min_flexion_deg=cfg.min_knee_flexion_deg,
        )
    except ValueError as err:
        raise InputError(f"{path}: {err}") from None
    return frames, data, {**frames.report(), "preprocessing": None}


# ----------------------------------------------------------------------------------------- check


def check_file(
    model: JointLimitModel,
    poses_path: str | Path,
    *,
    markerset: str | None = None,
    units: str | None = None,
    side: str = "right",
    joint: str | None = None,
    bvh_joint: str | None = None,
) -> list[tuple[object, ...]]:
    """Rows ``(frame, valid, field, distance_deg, reason)`` (:data:`CHECK_HEADER`) for every
    frame of a poses file.

    ``valid`` is 1 or 0; frames that cannot be evaluated get ``None`` in ``valid``, ``field`` and
    ``distance_deg`` and a ``reason``. A quaternion table (``frame,w,x,y,z``, real part first) is
    taken as the shoulder rotation in the model's reference frame; a marker file goes through
    :func:`armtrack.limits.frames_from_markers` with the model's reference and elbow-flexion threshold.

    The model's joint decides which frames are computed; ``joint`` (``"shoulder"``/``"hip"``,
    or a BVH shoulder joint name as in :func:`fit_files`) must agree with it.

    Raises:
        InputError: the model is for another side or joint, the poses file is unreadable, or its
            markers cannot give the model's reference frame.
    """
    import torch

    from armtrack.limits.io import read_poses
    from armtrack.limits.joints import joint_frames, joint_reading, resolve_joint

    side_ = _check_side(side)
    asked, bvh_joint = resolve_joint(joint, bvh_joint)
    if joint is not None and asked != model.joint:
        raise InputError(
            f"the model is for the {model.joint} joint but --joint is {asked}; pass --joint "
            f"{model.joint}, or fit a {asked} model (armtrack limits fit --joint {asked})"
        )
    if side_ != model.side:
        raise InputError(
            f"the model is for the {model.side} side but --side is {side_}; pass --side {model.side} "
            f"to check {model.side}-arm poses, or fit a {side_} model (armtrack limits fit --side {side_})"
        )
    path = require_input_file(poses_path, "poses file")
    how = joint_reading(path, model.joint, markerset=markerset, side=side_, bvh_joint=bvh_joint)
    poses = read_poses(path, units=units, side=side_, **how)
    frame_numbers = [int(f) for f in poses.frame_numbers]
    n = len(frame_numbers)
    reasons = [""] * n
    q = torch.full((n, 4), math.nan, dtype=torch.float64)
    if poses.kind == "quaternions":
        reasons = list(poses.reasons)
        q = torch.as_tensor(poses.quaternions, dtype=torch.float64)
    elif poses.markers is not None:
        try:
            frames = joint_frames(
                model.joint,
                poses.markers.markers,
                side=side_,
                reference="auto" if model.reference == "skeleton" else model.reference,  # type: ignore[arg-type]
                min_flexion_deg=model_min_flexion(model),
            )
            if frames.reference != model.reference:
                raise ValueError(
                    f"the markers give the {frames.reference} reference frame, not the model's"
                )
        except ValueError as err:
            hint = (
                "the model was fitted in the ISB pelvis frame: map RASIS, LASIS, RPSIS, LPSIS in "
                "the --markerset"
                if model.reference == "isb" and model.joint == "hip"
                else "the model was fitted in the ISB thorax frame: map IJ, PX, C7, T8 in the "
                "--markerset, or check with a model fitted on lab-frame data"
                if model.reference == "isb"
                else f"the model was fitted in the {model.reference} reference frame"
            )
            raise InputError(f"{poses_path}: {err} ({hint})") from None
        reasons = list(frames.reasons)
        q[frames.frame_index] = frames.quaternions
        if model.joint == "shoulder":  # dropouts are not judged, as they are not fitted
            from armtrack.limits.io.preprocess import dropout_reasons, model_preprocessing

            reasons = dropout_reasons(poses.markers, reasons, model_preprocessing(model))
    ok = torch.tensor([r == "" for r in reasons], dtype=torch.bool)
    valid: list[bool] = []
    field: list[float] = []
    dist: list[float] = []
    if bool(ok.any()):
        qo = q[ok]
        valid = model.contains(qo).tolist()
        field = model.field(qo).tolist()
        dist = model.distance_deg(qo).tolist()
    rows: list[tuple[object, ...]] = []
    j = 0
    for i in range(n):
        if reasons[i]:
            rows.append((frame_numbers[i], None, None, None, reasons[i]))
        else:
            rows.append((frame_numbers[i], int(bool(valid[j])), field[j], dist[j], ""))
            j += 1
    return rows


def check_summary(rows: Sequence[Sequence[object]]) -> dict[str, Any]:
    """Counts of :func:`check_file`'s rows: ``frames``, ``valid``, ``invalid``,
    ``not_evaluated`` and ``reasons`` (why not → how many frames)."""
    n_valid = sum(1 for r in rows if r[1] == 1)
    n_invalid = sum(1 for r in rows if r[1] == 0)
    reasons: dict[str, int] = {}
    for r in rows:
        if r[4]:
            reasons[str(r[4])] = reasons.get(str(r[4]), 0) + 1
    return {
        "frames": len(rows),
        "valid": n_valid,
        "invalid": n_invalid,
        "not_evaluated": len(rows) - n_valid - n_invalid,
        "reasons": reasons,
    }


# -------------------------------------------------------------------------------------- evaluate


def trial_quaternions(
    model: JointLimitModel, subject_dir: str | Path
) -> tuple[torch.Tensor, dict[str, Any]]:
    """Shoulder rotations ``(n, 4)`` (w, x, y, z) of a synthetic subject's ``trials.csv``, computed
    with the model's side, reference frame and elbow threshold, and the frames' report."""
    from armtrack.limits.frames import frames_from_markers
    from armtrack.limits.io import read_markers

    data = read_markers(Path(subject_dir) / "trials.csv")
    frames = frames_from_markers(
        data.markers,
        side=model.side,  # type: ignore[arg-type]
        reference=model.reference,  # type: ignore[arg-type]
        min_elbow_flexion_deg=model_min_flexion(model),
    )
    return frames.quaternions, frames.report()


def evaluate_model(
    model: JointLimitModel, truth_dir: str | Path, *, n_uniform_clamp: int = 2000
) -> dict[str, Any]:
    """The model and three baselines fitted on the truth folder's trials, scored against the truth.

    The baselines (:class:`armtrack.limits.baselines.EulerBox`, :class:`armtrack.limits.baselines.SwingTwistCone`,
    :class:`armtrack.limits.baselines.NearestNeighbourField`) are fitted on ``trials.csv`` through the same
    pipeline as :func:`fit_files` (:func:`trial_quaternions`).

    Returns:
        ``{"rows": [...], "trial_frames": {...}, "baselines": {...}, "truth": str, ...}``; rows as
        :func:`armtrack.limits.evaluate.evaluate` gives them, the model's first (named ``"model"``).

    Raises:
        InputError: the folder is not a synthetic subject, or the model is for the left side (the
            synthetic subject is a right shoulder).
    """
    from armtrack.limits.baselines import EulerBox, NearestNeighbourField, SwingTwistCone
    from armtrack.limits.evaluate import evaluate
    from armtrack.limits.synth import load_synthetic_subject

    d = Path(truth_dir)
    if not d.is_dir():
        raise InputError(
            f"{d}: truth folder not found; write one with `armtrack limits synth -o {d}`"
        )
    if model.joint != "shoulder":
        raise InputError(
            f"the model is of the {model.joint} joint, but a synthetic truth exists only for the "
            f"shoulder (armtrack limits synth writes a right shoulder); a {model.joint} model "
            f"cannot be scored against a truth — check it on recordings instead "
            f"(armtrack limits check)"
        )
    files = load_synthetic_subject(d)
    if model.side != "right":
        raise InputError(
            f"the model is for the {model.side} side, but a synthetic subject is a right shoulder; "
            f"evaluate a right model"
        )
    q, report = trial_quaternions(model, d)
    if len(q) < MIN_FRAMES:
        raise InputError(f"{d / 'trials.csv'}: only {len(q)} usable frames to fit the baselines")
    t0 = time.perf_counter()
    baselines = {
        "euler_box": EulerBox.fit(q),
        "swing_twist_cone": SwingTwistCone.fit(q),
        "nearest_neighbour": NearestNeighbourField.fit(q),
    }
    fit_s = time.perf_counter() - t0
    rows = evaluate({MODEL_ROW: model, **baselines}, files, n_uniform_clamp=n_uniform_clamp)
    return {
        "truth": str(d),
        "trial_frames": report,
        "baselines_fit_seconds": fit_s,
        "baselines": {k: repr(v) for k, v in baselines.items()},
        "model": {
            "method": model.method,
            "primitives": model.blobs.n_primitives,
            "side": model.side,
            "reference": model.reference,
        },
        "rows": rows,
    }


# ----------------------------------------------------------------------------------------- synth


def subject_rom(subject: str | Path | None = None) -> SubjectROM:
    """A :class:`armtrack.limits.synth.SubjectROM` from a YAML file (degrees), or the built-in one.

    Raises:
        ConfigError: a missing or bad file (unknown keys are an error).
    """
    from armtrack.config import load_config
    from armtrack.limits.synth import SubjectROM

    return load_config(SubjectROM, subject) if subject is not None else SubjectROM()


def synth_subject(
    out: str | Path,
    subject: SubjectROM | str | Path | None = None,
    *,
    seed: int = 0,
    frames: int = 24000,
    noise_mm: float = 1.5,
    test_poses: int = 200_000,
) -> Path:
    """Write a synthetic subject with a known range of motion into the folder ``out``.

    Args:
        out: the folder (created).
        subject: a :class:`armtrack.limits.synth.SubjectROM`, or its YAML file (degrees);
            default: the built-in subject.
        seed: seeds the trials and the test poses.
        frames: trial frames.
        noise_mm: Gaussian marker noise, mm per coordinate.
        test_poses: uniform test poses; the band, inverted and valid sets get 1/10, 1/20, 1/10.

    Returns:
        The folder written.

    Raises:
        InputError: a value out of range; ConfigError: a bad subject file.
    """
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise InputError(f"--frames: expected a positive number, got {frames}")
    if not math.isfinite(noise_mm) or noise_mm < 0:
        raise InputError(f"--noise-mm: expected a non-negative number, got {noise_mm}")
    if isinstance(test_poses, bool) or not isinstance(test_poses, int) or test_poses < 20:
        raise InputError(f"--test-poses: expected at least 20, got {test_poses}")
    from armtrack.limits.synth import SubjectROM, write_synthetic_subject

    rom = subject if isinstance(subject, SubjectROM) else subject_rom(subject)
    return write_synthetic_subject(
        out,
        rom,
        seed=seed,
        n_frames=frames,
        noise_mm=noise_mm,
        n_uniform=test_poses,
        n_band=max(test_poses // 10, 2),
        n_inverted=max(test_poses // 20, 1),
        n_valid=max(test_poses // 10, 1),
    )
