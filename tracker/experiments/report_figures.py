"""The figures of the experiment report (:func:`armtrack.tracker.experiments.report.build_report`).

Each figure function takes the parsed :class:`armtrack.tracker.experiments.report_data.Runs` and the settings in
report order (baseline first) and returns PNG bytes, or None when there is nothing to draw.
matplotlib is imported inside the functions (Agg backend), never at import time; the PNGs carry no
timestamp or software metadata, so redrawing the same runs gives identical bytes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from armtrack.plotting import png_bytes, pyplot
from armtrack.tracker.experiments.report_data import STAGES, Runs, nanmean

__all__ = ["errors_figure", "inverted_figure", "speed_figure", "twist_figure"]

_FLEXED_DEG = 30.0  # the flexed-frame threshold of sequence_metrics (for the scatter's marker line)


def _colours(settings: Sequence[str]) -> dict[str, Any]:
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    return {s: cmap(i % 10) for i, s in enumerate(settings)}


def _pooled(runs: Runs, setting: str, key: str) -> np.ndarray:
    parts = [
        r.per_frame[key]
        for r in runs.runs
        if r.setting == setting and r.status == "done" and r.per_frame is not None
    ]
    return np.concatenate(parts) if parts else np.zeros(0)


def errors_figure(runs: Runs, settings: Sequence[str]) -> bytes | None:
    data = {
        k: [_pooled(runs, s, k) for s in settings]
        for k in ("twist_error_deg", "elbow_error_mm", "wrist_error_mm")
    }
    if not any(a.size for a in data["twist_error_deg"]):
        return None
    plt = pyplot()
    colours = _colours(settings)
    fig, axes = plt.subplots(1, 3, figsize=(4.0 * 3, 3.6))
    for ax, (key, label) in zip(
        axes,
        (
            ("twist_error_deg", "twist error (°)"),
            ("elbow_error_mm", "elbow error (mm)"),
            ("wrist_error_mm", "wrist error (mm)"),
        ),
        strict=True,
    ):
        vals = [a[np.isfinite(a)] for a in data[key]]
        pos = [i for i, v in enumerate(vals) if v.size]
        bp = ax.boxplot(
            [vals[i] for i in pos],
            positions=pos,
            widths=0.6,
            patch_artist=True,
            flierprops={"markersize": 2, "alpha": 0.4},
            medianprops={"color": "k"},
        )
        for patch, i in zip(bp["boxes"], pos, strict=True):
            patch.set_facecolor(colours[settings[i]])
            patch.set_alpha(0.7)
        ax.set_xticks(range(len(settings)), settings, rotation=20, fontsize=9)
        ax.set_xlim(-0.6, len(settings) - 0.4)
        ax.set_ylabel(label)
        ax.set_xlabel("setting")
        ax.grid(axis="y", alpha=0.3)
    axes[0].axhline(90, color="0.5", lw=0.8, ls="--")
    fig.suptitle("Per-frame errors, pooled over the done runs of each setting", fontsize=10)
    return png_bytes(fig)


def inverted_figure(runs: Runs, settings: Sequence[str]) -> bytes | None:
    groups = [*runs.motions(), "all"]
    values = np.full((len(settings), len(groups)), np.nan)
    for i, s in enumerate(settings):
        for j, g in enumerate(groups):
            d = [
                r.metrics["inverted_fraction"]
                for r in runs.runs
                if r.setting == s and r.status == "done" and g in ("all", r.motion)
            ]
            values[i, j] = 100 * nanmean(d)
    if not np.isfinite(values).any():
        return None
    plt = pyplot()
    colours = _colours(settings)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(groups) + 2), 3.6))
    width = 0.8 / len(settings)
    x = np.arange(len(groups))
    for i, s in enumerate(settings):
        xi = x + (i - (len(settings) - 1) / 2) * width
        ax.bar(xi, np.nan_to_num(values[i]), width, color=colours[s], label=s)
        for xv, v in zip(xi, values[i], strict=True):
            text = f"{v:.0f}" if math.isfinite(v) else "n/a"
            ax.annotate(text, (xv, np.nan_to_num(v)), ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, groups)
    ax.set_xlabel("motion")
    ax.set_ylabel("inverted frames, mean over runs (%)")
    ax.set_ylim(0, max(5.0, float(np.nanmax(values)) * 1.15))
    ax.legend(title="setting", fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("Inverted-frame rate per setting and motion", fontsize=10)
    return png_bytes(fig)


def twist_figure(runs: Runs, settings: Sequence[str]) -> bytes | None:
    pts = {
        s: (_pooled(runs, s, "true_elbow_flexion_deg"), _pooled(runs, s, "twist_error_deg"))
        for s in settings
    }
    allx = np.concatenate([p[0] for p in pts.values()])
    allx = allx[np.isfinite(allx)]
    if not allx.size:
        return None
    plt = pyplot()
    colours = _colours(settings)
    lo, hi = math.floor(allx.min() / 10) * 10, math.ceil(allx.max() / 10) * 10
    edges = np.arange(lo, max(hi, lo + 10) + 10, 10.0)
    fig, ax = plt.subplots(figsize=(7.0, 4.2))
    for s in settings:
        x, y = pts[s]
        ok = np.isfinite(x) & np.isfinite(y)
        x, y = x[ok], y[ok]
        if not x.size:
            continue
        ax.scatter(x, y, s=6, alpha=0.35, color=colours[s], rasterized=True, lw=0)
        idx = np.digitize(x, edges) - 1
        centres, med = [], []
        for b in range(len(edges) - 1):
            sel = idx == b
            if sel.any():
                centres.append(0.5 * (edges[b] + edges[b + 1]))
                med.append(float(np.median(y[sel])))
        ax.plot(centres, med, "o-", color=colours[s], ms=4, lw=1.8, label=f"{s} (binned median)")
    ax.axhline(90, color="0.5", lw=0.8, ls="--")
    ax.axvline(_FLEXED_DEG, color="0.7", lw=0.8, ls=":")
    ax.set_xlabel("true elbow flexion (°)")
    ax.set_ylabel("twist error (°)")
    ax.set_ylim(0, 180)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title("Twist error against true elbow flexion (per frame, 10° bins)", fontsize=10)
    return png_bytes(fig)


def speed_figure(runs: Runs, settings: Sequence[str]) -> bytes | None:
    values = np.zeros((len(STAGES), len(settings)))
    for j, s in enumerate(settings):
        t = [r.timing for r in runs.runs if r.setting == s and r.status == "done" and r.timing]
        for i, st in enumerate(STAGES):
            values[i, j] = nanmean(x.seconds_per_frame(st) for x in t)
    if not np.isfinite(values).any():
        return None
    values = np.nan_to_num(values)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(settings) + 2), 3.6))
    x = np.arange(len(settings))
    bottom = np.zeros(len(settings))
    for i, (st, colour) in enumerate(zip(STAGES, ("#8da0cb", "#66c2a5", "#fc8d62"), strict=True)):
        ax.bar(x, values[i], 0.6, bottom=bottom, color=colour, label=st)
        bottom += values[i]
    for xi, total in zip(x, bottom, strict=True):
        ax.annotate(f"{total:.3f}", (xi, total), ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, settings, rotation=20, fontsize=9)
    ax.set_xlabel("setting")
    ax.set_ylabel("seconds per frame, mean over runs (s)")
    ax.set_ylim(0, max(float(bottom.max()) * 1.15, 1e-3))
    ax.legend(title="stage", fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("Time per frame by stage", fontsize=10)
    return png_bytes(fig)
