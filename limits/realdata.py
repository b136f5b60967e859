"""Judging a model on real recordings, without a truth: :func:`evaluate_sessions`.

A real range-of-motion session has no labelled invalid poses, so the evaluation asks what can be
asked of real frames alone:

* **Held-out acceptance** (cross-validation by time blocks): each session's usable frames are split
  into ``folds`` contiguous blocks in time; for each block a model is fitted on the other blocks
  with the evaluated model's own settings (its provenance records them) and must accept the
  held-out frames — real poses the subject did reach. Contiguous blocks, not random frames, so a
  held-out frame is not a near-copy of its training neighbours.
* **Turned-frame rejection**: the same held-out frames turned a half turn (180°) and a quarter
  turn (±90°) about the upper arm (``q ⊗ Rx(angle)``: local x is the humerus, ``a1``). Such a
  twist keeps the arm direction but leaves any real twist range, so a model must reject it; the
  half turn is the main figure, the quarter turn the harder one (it may stay inside a wide twist
  range at some elevations).
* **The model itself** (no refit) on all frames: acceptance and turned-frame rejection.
* **Coverage**: which fraction of the model's valid set, on a coarse swing–twist grid
  (elevation × plane of elevation × twist, :data:`COVERAGE_BINS_DEG`), the session's frames
  reach; a warning when it is below :data:`LOW_COVERAGE` (e.g. a balancing trial that barely moves
  the arm: the acceptance figures then say nothing about the rest of the range).
* **A picture** (:func:`plot_sessions`): the frames on elevation × twist slices of the model's
  valid set, coloured by whether their held-out fit accepted them.

Angles follow :func:`armtrack.limits.rotations.compose_swing_twist`; quaternions are
(w, x, y, z), real part first.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from armtrack.errors import InputError

if TYPE_CHECKING:
    import torch

    from armtrack.limits.io.preprocess import Preprocessing
    from armtrack.limits.model import JointLimitModel, LimitsConfig

__all__ = [
    "COVERAGE_BINS_DEG",
    "DEFAULT_FOLDS",
    "LOW_COVERAGE",
    "LOW_GRID_SPAN",
    "REALDATA_COLUMNS",
    "coverage",
    "evaluate_sessions",
    "format_realdata",
    "plot_sessions",
    "turned",
]

log = logging.getLogger(__name__)

#: Time blocks of the cross-validation.
DEFAULT_FOLDS = 5

#: Bin widths (degrees) of the coverage grid: elevation, plane of elevation, twist.
COVERAGE_BINS_DEG = (15.0, 30.0, 30.0)

#: Coverage below this fraction of the model's valid grid cells gets a warning.
LOW_COVERAGE = 0.3

#: Frames that reach fewer than this fraction of all cells of the grid get a warning (a model
#: fitted on them knows only a small part of any shoulder's range).
LOW_GRID_SPAN = 0.05

#: Columns of a result row (per block and overall).
REALDATA_COLUMNS = (
    "block",
    "train_frames",
    "test_frames",
    "accepted",
    "half_turn_rejected",
    "quarter_turn_rejected",
)


def turned(q: torch.Tensor, angle_deg: float) -> torch.Tensor:
    """``q ⊗ Rx(angle)``: the rotations ``(n, 4)`` turned about the upper arm (local x, ``a1``)."""
    import torch

    from armtrack.limits.rotations import canonical_quaternion, quaternion_multiply

    h = math.radians(angle_deg) / 2.0
    r = torch.tensor([math.cos(h), math.sin(h), 0.0, 0.0], dtype=q.dtype).expand_as(q)
    return canonical_quaternion(quaternion_multiply(q, r))


def _scores(model: JointLimitModel, q: torch.Tensor) -> dict[str, float]:
    import torch

    def rate(x: torch.Tensor) -> float:
        return float(model.contains(x).to(torch.float64).mean())

    quarter = torch.cat((turned(q, 90.0), turned(q, -90.0)))
    return {
        "accepted": rate(q),
        "half_turn_rejected": 1.0 - rate(turned(q, 180.0)),
        "quarter_turn_rejected": 1.0 - rate(quarter),
    }


def _bins(q: torch.Tensor) -> torch.Tensor:
    """Flat coverage-grid cell index ``(n,)`` of rotations ``(n, 4)``."""
    import torch

    from armtrack.limits.rotations import decompose_swing_twist

    th, ph, tw = decompose_swing_twist(q)
    b_th, b_ph, b_tw = COVERAGE_BINS_DEG
    n_th, n_ph, n_tw = round(180 / b_th), round(360 / b_ph), round(360 / b_tw)
    i = torch.clamp((th / b_th).floor().long(), 0, n_th - 1)
    j = torch.clamp(((ph + 180.0) / b_ph).floor().long(), 0, n_ph - 1)
    k = torch.clamp(((tw + 180.0) / b_tw).floor().long(), 0, n_tw - 1)
    return (i * n_ph + j) * n_tw + k


def coverage(model: JointLimitModel, q: torch.Tensor) -> dict[str, Any]:
    """Which fraction of the model's valid set (coarse swing–twist grid) the rotations reach.

    A cell of :data:`COVERAGE_BINS_DEG` is *valid* when the model contains its centre; it is
    *reached* when a rotation of ``q`` ``(n, 4)`` falls in it.

    Returns:
        ``{"grid_cells", "grid_span", "valid_cells", "reached_cells", "reached_outside",
        "fraction", "bins_deg", "warning"}``: ``fraction`` of the valid cells reached,
        ``grid_span`` the fraction of all grid cells reached; ``warning`` is a sentence when
        ``fraction < LOW_COVERAGE`` or ``grid_span < LOW_GRID_SPAN``, else ``None``.
    """
    import torch

    from armtrack.limits.rotations import compose_swing_twist

    b_th, b_ph, b_tw = COVERAGE_BINS_DEG
    th = torch.arange(b_th / 2, 180.0, b_th, dtype=torch.float64)
    ph = torch.arange(-180.0 + b_ph / 2, 180.0, b_ph, dtype=torch.float64)
    tw = torch.arange(-180.0 + b_tw / 2, 180.0, b_tw, dtype=torch.float64)
    g = torch.meshgrid(th, ph, tw, indexing="ij")
    centres = compose_swing_twist(*g).reshape(-1, 4)
    valid = model.contains(centres)
    reached = torch.zeros_like(valid)
    if len(q):
        reached[torch.unique(_bins(q))] = True
    n_valid = int(valid.sum())
    n_hit = int((valid & reached).sum())
    frac = n_hit / n_valid if n_valid else math.nan
    warning = None
    if n_valid == 0:
        warning = (
            f"the model's valid set holds no cell centre of the coarse {b_th:g}°×{b_ph:g}°×{b_tw:g}° "
            f"grid (it is very small); coverage is undefined"
        )
    elif frac < LOW_COVERAGE:
        warning = (
            f"the frames reach only {frac:.0%} of the model's valid set (coarse grid of "
            f"{b_th:g}°×{b_ph:g}°×{b_tw:g}°); a session that barely moves the arm (e.g. a balancing "
            f"trial) says little about the rest of the range"
        )
    n_reached = int(reached.sum())
    span = n_reached / reached.numel()
    if span < LOW_GRID_SPAN:
        small = (
            f"the frames span only {n_reached} of the {reached.numel()} cells of the coarse "
            f"swing–twist grid ({span:.1%}): a model fitted on such a session (e.g. a balancing "
            f"trial) knows a small part of the range"
        )
        warning = small if warning is None else f"{warning}; {small}"
    return {
        "grid_cells": int(reached.numel()),
        "grid_span": span,
        "valid_cells": n_valid,
        "reached_cells": n_hit,
        "reached_outside": int((reached & ~valid).sum()),
        "fraction": frac,
        "bins_deg": list(COVERAGE_BINS_DEG),
        "warning": warning,
    }


def _blocks(n: int, folds: int) -> list[range]:
    edges = [round(i * n / folds) for i in range(folds + 1)]
    return [range(edges[i], edges[i + 1]) for i in range(folds)]


def evaluate_sessions(
    model: JointLimitModel,
    sessions: Sequence[str | Path],
    *,
    markerset: str | Path | Mapping[str, object] | None = None,
    units: str | None = None,
    joint: str | None = None,
    folds: int = DEFAULT_FOLDS,
    config: LimitsConfig | Mapping[str, Any] | None = None,
    preprocessing: Preprocessing | None = None,
    figure: str | Path | None = None,
) -> dict[str, Any]:
    """Evaluate a model on real sessions without a truth (the module docstring says how).

    Args:
        model: the model to judge; its side, reference frame and elbow threshold read the files.
        sessions: marker files (any format :func:`armtrack.limits.io.read_markers` reads).
        markerset, units, joint: how to read them.
        folds: time blocks per session (fold ``j`` holds out block ``j`` of every session).
        config: the refits' settings (default: the model's own, from its provenance).
        preprocessing: marker preprocessing (default: the model's own, else the dropout check).
        figure: where to write the picture (PNG), or None.

    Returns:
        ``{"blocks": [row per fold], "overall": {...}, "model_on_all": {...}, "coverage": {...},
        "sessions": [per file: frames, drops, reference], "folds", "config", "figure"}``;
        rows have the :data:`REALDATA_COLUMNS`; ``overall`` pools every held-out frame.

    Raises:
        InputError: no sessions, a bad ``folds``, an unreadable file, markers that cannot give the
            model's reference frame, or too few usable frames for a fold's fit.
    """
    import torch

    from armtrack.limits.io.preprocess import model_preprocessing, read_session_frames
    from armtrack.limits.model import JointLimitModel
    from armtrack.limits.workflows import MIN_FRAMES, model_min_flexion, require_input_file

    if not sessions:
        raise InputError("--data: no session files; pass one or more marker files")
    if getattr(model, "joint", "shoulder") != "shoulder":
        raise InputError(
            f"the model is of the {model.joint} joint; the real-session evaluation reads arm "
            f"markers and judges shoulder models only"
        )
    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
        raise InputError(f"--folds: expected a whole number >= 2, got {folds}")
    cfg = config if config is not None else model.provenance.get("config")
    if cfg is None:
        raise InputError(
            "the model file does not record its fit settings (provenance.config); refit it with "
            "armtrack limits fit, or pass the settings (config=...)"
        )
    if preprocessing is None:
        preprocessing = model_preprocessing(model)
    side = model.side if model.side in ("right", "left") else "right"
    per_session, series = [], []
    for s in sessions:
        path = require_input_file(s, "session file")
        frames, _, rep = read_session_frames(
            path,
            markerset=markerset,
            units=units,
            joint=joint,
            side=side,  # type: ignore[arg-type]
            reference=model.reference,  # type: ignore[arg-type]
            min_elbow_flexion_deg=model_min_flexion(model),
            preprocessing=preprocessing,
        )
        if rep["used"] < folds:
            raise InputError(
                f"{path}: only {rep['used']} usable frames, fewer than the {folds} time blocks; "
                f"dropped: {rep['dropped_by_reason'] or 'none'}"
            )
        per_session.append({"path": str(path), **rep})
        series.append(frames.quaternions)
    splits = [_blocks(len(q), folds) for q in series]
    rows: list[dict[str, Any]] = []
    held: list[torch.Tensor] = []
    held_ok: list[torch.Tensor] = []
    for j in range(folds):
        test = torch.cat([q[list(sp[j])] for q, sp in zip(series, splits, strict=True)])
        train = torch.cat(
            [
                q[[i for b, r in enumerate(sp) if b != j for i in r]]
                for q, sp in zip(series, splits, strict=True)
            ]
        )
        if len(train) < MIN_FRAMES:
            raise InputError(
                f"fold {j + 1}: only {len(train)} training frames (need {MIN_FRAMES}); record a "
                f"longer session or use fewer --folds"
            )
        try:
            m = JointLimitModel.fit(train, cfg, side=model.side, reference=model.reference)
        except ValueError as err:
            raise InputError(f"fold {j + 1}: cannot fit on the other blocks: {err}") from None
        held.append(test)
        held_ok.append(m.contains(test))
        n_test = len(test)
        row = {"block": j + 1, "train_frames": len(train), "test_frames": n_test}
        row.update(_scores(m, test))
        rows.append(row)
        log.info("block %d/%d: accepted %.3f", j + 1, folds, row["accepted"])
    n_all = sum(r["test_frames"] for r in rows)
    overall: dict[str, Any] = {"block": "all", "train_frames": None, "test_frames": n_all}
    for key in REALDATA_COLUMNS[3:]:
        overall[key] = sum(r[key] * r["test_frames"] for r in rows) / n_all
        overall[f"{key}_min"] = min(r[key] for r in rows)
    q_all = torch.cat(series)
    cov = coverage(model, q_all)
    if cov["warning"]:
        log.warning("%s", cov["warning"])
    result: dict[str, Any] = {
        "blocks": rows,
        "overall": overall,
        "model_on_all": {"frames": len(q_all), **_scores(model, q_all)},
        "coverage": cov,
        "sessions": per_session,
        "folds": folds,
        "config": cfg if isinstance(cfg, Mapping) else _as_dict(cfg),
        "model": {"side": model.side, "reference": model.reference, "method": model.method},
        "figure": None,
    }
    if figure is not None:
        result["figure"] = str(plot_sessions(model, torch.cat(held), torch.cat(held_ok), figure))
    return result


def format_realdata(result: Mapping[str, Any], title: str = "limits eval --data") -> str:
    """:func:`evaluate_sessions`'s result as plain text: a Markdown table (blocks, all held-out
    frames, the model itself), then frame counts, coverage and any warning, one line each."""

    def f(v: object) -> str:
        return "" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)

    head = ("block", "train", "test", "accepted", "half turn rejected", "quarter turn rejected")
    lines = [title, "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = [*result["blocks"], result["overall"]]
    for r in rows:
        lines.append("| " + " | ".join(f(r[k]) for k in REALDATA_COLUMNS) + " |")
    a = result["model_on_all"]
    lines.append(
        f"| model, no refit | | {a['frames']} | {f(a['accepted'])} | "
        f"{f(a['half_turn_rejected'])} | {f(a['quarter_turn_rejected'])} |"
    )
    for s in result["sessions"]:
        drops = ", ".join(f"{v} {k}" for k, v in s["dropped_by_reason"].items()) or "none"
        lines.append(f"{s['path']}: {s['used']} of {s['frames']} frames used; dropped: {drops}")
    c = result["coverage"]
    lines.append(
        f"coverage: {c['reached_cells']} of {c['valid_cells']} valid grid cells reached "
        f"({f(c['fraction'])}); {c['reached_outside']} reached cells outside the model; the "
        f"frames span {f(c['grid_span'])} of the whole grid"
    )
    if c["warning"]:
        lines.append(f"warning: {c['warning']}")
    if result.get("figure"):
        lines.append(f"figure: {result['figure']}")
    return "\n".join(lines)


def _as_dict(cfg: object) -> dict[str, Any]:
    from armtrack.config import config_to_dict

    return config_to_dict(cfg)


def plot_sessions(
    model: JointLimitModel,
    q: torch.Tensor,
    accepted: torch.Tensor,
    path: str | Path,
    *,
    planes_deg: tuple[float, ...] = (0.0, 90.0, 180.0, -90.0),
    plane_window_deg: float = 20.0,
) -> Path:
    """Real frames on slices of the model's valid set (:func:`armtrack.limits.figures.plot_slices`):
    the frames ``q`` ``(n, 4)`` within ``plane_window_deg`` of each plane, green where
    ``accepted`` ``(n,)`` (the fit on the other time blocks accepted them), red where not."""
    import torch

    from armtrack.limits.figures import plot_slices

    ok = accepted.to(torch.bool)
    return plot_slices(
        model,
        path,
        q,
        [(ok, "tab:green"), (~ok, "tab:red")],
        planes_deg=planes_deg,
        plane_window_deg=plane_window_deg,
        count=lambda _, sel: f": {int(sel[0].sum())} accepted, {int(sel[1].sum())} rejected",
        dot_size=3.0,
        dot_alpha=0.6,
        title=(
            f"model valid set (blue, {model.method}) and real frames within "
            f"±{plane_window_deg:g}° of the plane: green accepted, red rejected by the fit on the "
            "other time blocks"
        ),
    )
