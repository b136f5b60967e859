"""Score joint-limit models against a synthetic subject's ground truth.

A model is anything :class:`LimitLike`: ``contains(q) -> bool (n,)`` and ``project(q) -> (n, 4)``
for ``q`` a float64 tensor ``(n, 4)`` of (w, x, y, z) quaternions in the ISB thorax frame
(:mod:`armtrack.limits.frames`). The truth and the test poses come from :mod:`armtrack.limits.synth`.

Metrics (one row per model; fractions in [0, 1], angles in degrees):

* ``iou`` — intersection over union of the accepted set with the valid set, on ``uniform`` poses
  (a Monte-Carlo estimate over SO(3));
* ``band_accuracy`` — accuracy on the ``band`` set (within 20° of the boundary, half each side);
* ``inverted_rejection`` — fraction of ``inverted`` poses (valid turned 180° about the humerus)
  rejected;
* ``valid_recall`` — fraction of ``valid`` poses accepted;
* ``clamp_*`` — on the invalid poses of the ``band`` set (primary) and, as ``uniform_clamp_*``, on
  a sample of invalid ``uniform`` poses: ``clamp_success`` = fraction whose projection is valid
  under the truth; ``clamp_lands_inside`` = fraction the model itself accepts after projecting;
  ``clamp_moved_deg_median`` = median geodesic angle moved; ``clamp_nearest_deg_median`` =
  median true angle to the nearest valid orientation; ``clamp_excess_ratio`` = the median over
  poses of moved / nearest (1 is optimal; below 1 means the clamp stopped short of the valid set);
  ``clamp_success_when_rejected`` and ``clamp_excess_when_rejected`` = ``clamp_success`` and
  ``clamp_excess_ratio`` among the poses the model rejects (the clamp's quality apart from what
  the model wrongly accepts, which it leaves where they are: ratio 0);
* ``seconds`` — the time the model took to answer all the queries.

The truth itself (:class:`armtrack.limits.synth.SyntheticSubject`, whose ``project`` is the exact nearest
valid orientation) is the reference row: ``evaluate(..., include_truth=True)`` adds it as
``"truth"``. It is the ceiling a perfect model reaches (not the truth seen through marker noise).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from armtrack.limits.rotations import geodesic_angle
from armtrack.limits.synth import (
    SyntheticSubject,
    SyntheticSubjectFiles,
    TestPoses,
    load_synthetic_subject,
)

__all__ = ["METRICS", "LimitLike", "evaluate", "format_table"]

log = logging.getLogger(__name__)

#: The metric columns of a row, in table order (after ``model``).
METRICS = (
    "iou",
    "band_accuracy",
    "inverted_rejection",
    "valid_recall",
    "clamp_success",
    "clamp_lands_inside",
    "clamp_moved_deg_median",
    "clamp_nearest_deg_median",
    "clamp_excess_ratio",
    "clamp_success_when_rejected",
    "clamp_excess_when_rejected",
    "uniform_clamp_success",
    "uniform_clamp_excess_ratio",
    "seconds",
)


@runtime_checkable
class LimitLike(Protocol):
    """What :func:`evaluate` needs of a joint-limit model."""

    def contains(self, q: torch.Tensor) -> torch.Tensor:
        """Bool ``(n,)``: whether each of ``q (n, 4)`` (float64, w x y z) is valid."""
        ...

    def project(self, q: torch.Tensor) -> torch.Tensor:
        """``(n, 4)``: the model's valid orientation for each of ``q (n, 4)``."""
        ...


def _resolve(data: object) -> tuple[SyntheticSubject, TestPoses]:
    if isinstance(data, str | Path):
        data = load_synthetic_subject(data)
    if isinstance(data, SyntheticSubjectFiles):
        return data.subject, data.test_poses
    if isinstance(data, Sequence) and len(data) == 2:
        subject, poses = data
        if isinstance(subject, SyntheticSubject) and isinstance(poses, TestPoses):
            return subject, poses
    raise TypeError(
        "data: expected a subject folder (str or Path), SyntheticSubjectFiles, or a "
        f"(SyntheticSubject, TestPoses) pair, got {type(data).__name__}"
    )


def _contains(model: LimitLike, q: torch.Tensor) -> torch.Tensor:
    out = torch.as_tensor(model.contains(q))
    if out.shape != q.shape[:1]:
        raise ValueError(
            f"contains: expected a bool tensor of shape {tuple(q.shape[:1])}, got {tuple(out.shape)}"
        )
    return out.to(torch.bool).cpu()


def _project(model: LimitLike, q: torch.Tensor) -> torch.Tensor:
    out = torch.as_tensor(model.project(q)).to(torch.float64).cpu()
    if out.shape != q.shape:
        raise ValueError(f"project: expected shape {tuple(q.shape)}, got {tuple(out.shape)}")
    return out / torch.linalg.vector_norm(out, dim=-1, keepdim=True).clamp_min(1e-300)


def _mean(x: torch.Tensor) -> float:
    return float(x.double().mean()) if x.numel() else math.nan


def _median(x: torch.Tensor) -> float:
    return float(x.double().median()) if x.numel() else math.nan


def _clamp_stats(
    model: LimitLike, subject: SyntheticSubject, q: torch.Tensor, nearest_deg: torch.Tensor
) -> dict[str, float]:
    if len(q) == 0:
        return dict.fromkeys(
            ("success", "inside", "moved", "nearest", "ratio", "rejected", "ratio_rejected"),
            math.nan,
        )
    p = _project(model, q)
    ok = subject.contains(p)
    rejected = ~_contains(model, q)
    moved = torch.rad2deg(geodesic_angle(q, p))
    ratio = moved / nearest_deg.clamp_min(1e-9)
    return {
        "success": _mean(ok),
        "rejected": _mean(ok[rejected]),
        "inside": _mean(_contains(model, p)),
        "moved": _median(moved),
        "nearest": _median(nearest_deg),
        "ratio": _median(ratio),
        "ratio_rejected": _median(ratio[rejected]),
    }


def evaluate(
    models: Mapping[str, LimitLike],
    data: object,
    *,
    n_uniform_clamp: int = 2000,
    include_truth: bool = False,
    seed: int = 0,
) -> list[dict[str, object]]:
    """Score each model against the truth; one row (a dict) per model.

    Args:
        models: name → model with ``contains`` and ``project`` (see :class:`LimitLike`).
        data: a subject folder written by :func:`armtrack.limits.synth.write_synthetic_subject`, its
            :class:`armtrack.limits.synth.SyntheticSubjectFiles`, or a ``(subject, test_poses)`` pair.
        n_uniform_clamp: how many invalid ``uniform`` poses to project for ``uniform_clamp_*``.
        include_truth: add the truth itself as a model named ``"truth"`` (the ceiling).
        seed: chooses the sample of invalid ``uniform`` poses.

    Returns:
        Rows with ``model`` and every name in :data:`METRICS`.

    Raises:
        TypeError: ``data`` is none of the accepted kinds, or a model lacks ``contains``/``project``.
        ValueError: a model answers with the wrong shape.

    Example:
        >>> from armtrack.limits.synth import SyntheticSubject, generate_test_poses
        >>> truth = SyntheticSubject()
        >>> poses = generate_test_poses(truth, n_uniform=500, n_band=40, n_inverted=20, n_valid=20)
        >>> row = evaluate({"truth": truth}, (truth, poses), n_uniform_clamp=20)[0]
        >>> row["iou"], row["clamp_success"]
        (1.0, 1.0)
    """
    subject, poses = _resolve(data)
    models = dict(models)
    if include_truth:
        models.setdefault("truth", subject)
    for name, m in models.items():
        if not isinstance(m, LimitLike):
            raise TypeError(
                f"models[{name!r}]: expected an object with contains(q) and project(q), got {type(m).__name__}"
            )
    sets = {n: poses.subset(n) for n in ("uniform", "band", "inverted", "valid")}
    band = sets["band"]
    band_bad = ~band.label
    band_q = band.quaternions[band_bad]
    band_near = -band.signed_distance_deg[band_bad]
    if len(band_near) and not bool(torch.isfinite(band_near).all()):
        band_near = torch.rad2deg(subject.nearest_valid_angle_rad(band_q))
    uni = sets["uniform"]
    bad_idx = torch.nonzero(~uni.label).flatten().numpy()
    rng = np.random.default_rng(seed)
    pick = torch.as_tensor(
        np.sort(rng.choice(bad_idx, size=min(n_uniform_clamp, len(bad_idx)), replace=False))
    )
    uni_q = uni.quaternions[pick] if len(pick) else torch.zeros(0, 4, dtype=torch.float64)
    uni_near = (
        torch.rad2deg(subject.nearest_valid_angle_rad(uni_q))
        if len(uni_q)
        else torch.zeros(0, dtype=torch.float64)
    )

    rows: list[dict[str, object]] = []
    for name, model in models.items():
        t0 = time.perf_counter()
        pred = _contains(model, uni.quaternions)
        lab = uni.label
        union = int((pred | lab).sum())
        iou = int((pred & lab).sum()) / union if union else math.nan
        band_acc = _mean(_contains(model, band.quaternions) == band.label)
        inv_rej = _mean(~_contains(model, sets["inverted"].quaternions))
        recall = _mean(_contains(model, sets["valid"].quaternions))
        cb = _clamp_stats(model, subject, band_q, band_near)
        cu = _clamp_stats(model, subject, uni_q, uni_near)
        seconds = time.perf_counter() - t0
        rows.append(
            {
                "model": name,
                "iou": iou,
                "band_accuracy": band_acc,
                "inverted_rejection": inv_rej,
                "valid_recall": recall,
                "clamp_success": cb["success"],
                "clamp_lands_inside": cb["inside"],
                "clamp_moved_deg_median": cb["moved"],
                "clamp_nearest_deg_median": cb["nearest"],
                "clamp_excess_ratio": cb["ratio"],
                "clamp_success_when_rejected": cb["rejected"],
                "clamp_excess_when_rejected": cb["ratio_rejected"],
                "uniform_clamp_success": cu["success"],
                "uniform_clamp_excess_ratio": cu["ratio"],
                "seconds": seconds,
            }
        )
        log.debug("evaluated %s in %.2f s", name, seconds)
    return rows


def format_table(rows: Sequence[Mapping[str, object]], *, digits: int = 3) -> str:
    """An aligned Markdown table of result rows (``model`` first, then :data:`METRICS` present).

    Example:
        >>> print(format_table([{"model": "a", "iou": 0.5}, {"model": "bb", "iou": 1.0}]))
        | model | iou   |
        |-------|-------|
        | a     | 0.500 |
        | bb    | 1.000 |
    """
    if not rows:
        return ""
    cols = ["model"] + [c for c in METRICS if any(c in r for r in rows)]
    for r in rows:  # then any other keys, once each, in first-seen order
        cols += [c for c in r if c not in cols]

    def cell(v: object) -> str:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.{digits}f}"
        return "" if v is None else str(v)

    table = [cols] + [[cell(r.get(c)) for c in cols] for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(cols))]
    lines = [
        "| " + " | ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) + " |"
        for row in table
    ]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(lines)
