# size: aggregation and the markdown and HTML writers of one report read best side by side.
"""The experiment report: does the joint-limit prior help, where, and by how much.

``armtrack batch EXPERIMENT.yaml -o RUNS/`` tracks many (scene, setting) pairs and writes a RUNS
folder; :func:`build_report` turns it (finished or partly finished) into ``RUNS/report.md``,
``RUNS/report.html`` (self-contained: figures embedded as base64 PNGs) and the figures under
``RUNS/report/``. The report is split in three modules: :mod:`armtrack.tracker.experiments.report_data` reads the RUNS
folder (its layout is described there; :func:`read_runs`, :class:`Runs`, :class:`Run`,
:class:`Timing` and :class:`ReportError` are re-exported here), :mod:`armtrack.tracker.experiments.report_figures`
draws the figures, and this module aggregates, compares settings and writes the markdown and HTML.

Conventions. A *condition* is everything but the setting: (scene, motion, rig, noise σ, seed);
comparisons between settings are paired per condition (the same scene tracked with the baseline
setting and with another). Aggregates are over done runs: inverted-frame rates are means of the
runs' fractions (in %), errors are medians of the runs' medians, the fit rate is the total fitted
frames over the total fit seconds. Every error is lower-is-better, so a negative change is an
improvement. Settings are listed baseline first, then by name; motions and scenes by name. The
output depends only on the inputs (no timestamps), so rebuilding gives identical files.

Importing this module imports neither torch, OpenCV nor open3d (a report builds on a machine
without them); matplotlib is imported inside the figure functions
(:mod:`armtrack.tracker.experiments.report_figures`).
"""

from __future__ import annotations

import base64
import html
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from armtrack.fileio import atomic_write
from armtrack.tracker.experiments.report_data import (
    METRIC_COLUMNS,
    STAGES,
    ReportError,
    Run,
    Runs,
    Timing,
    nanmean,
    nanmedian,
    read_runs,
)
from armtrack.tracker.experiments.report_figures import (
    errors_figure,
    inverted_figure,
    speed_figure,
    twist_figure,
)

__all__ = [
    "DEFAULT_TOLERANCES",
    "METRIC_COLUMNS",
    "Comparison",
    "ReportError",
    "Run",
    "Runs",
    "Timing",
    "build_report",
    "compare_settings",
    "read_runs",
]


#: Changes vs the baseline smaller than these count as "no clear change" (per compared metric).
DEFAULT_TOLERANCES: Mapping[str, float] = {
    "inverted_fraction": 1.0,  # percentage points
    "twist_error_deg_median_flexed": 1.0,  # degrees
    "elbow_error_mm_median": 0.5,  # millimetres
    "wrist_error_mm_median": 0.5,  # millimetres
}
#: Compared metrics: key, label, unit, scale from the stored value to the shown one, decimals.
_PAIRED = (
    ("inverted_fraction", "inverted frames", "pp", 100.0, 1),
    ("twist_error_deg_median_flexed", "twist error on flexed frames", "°", 1.0, 2),
    ("elbow_error_mm_median", "elbow error", "mm", 1.0, 2),
    ("wrist_error_mm_median", "wrist error", "mm", 1.0, 2),
)
_FIGURES = (
    "errors_by_setting.png",
    "inverted_by_motion.png",
    "twist_vs_flexion.png",
    "speed_by_stage.png",
)


@dataclass(frozen=True)
class Comparison:
    """A setting against the baseline on one motion (or ``"all"``), paired per condition.

    Attributes:
        deltas: per compared metric, the mean over pairs of (setting − baseline), in shown units
            (percentage points for the inverted rate, degrees, millimetres); NaN without pairs.
        verdicts: per metric ``"helps"`` / ``"hurts"`` / ``"no clear change"`` / ``"n/a"``.
        verdict: overall: ``"helps"``, ``"hurts"``, ``"mixed"``, ``"no clear change"`` or
            ``"n/a"`` (no pair of done runs).
    """

    motion: str
    setting: str
    baseline: str
    pairs: int
    deltas: Mapping[str, float]
    verdicts: Mapping[str, str]
    verdict: str
    unpaired: int = 0


# --------------------------------------------------------------------------------------------
# Aggregation


def _fit_rate(runs: Sequence[Run]) -> float:
    """Total fitted frames / total fit seconds over runs with timings (frames/s)."""
    t = [r.timing for r in runs if r.timing is not None]
    t = [x for x in t if math.isfinite(x.fit_s) and math.isfinite(x.fit_frames)]
    seconds = sum(x.fit_s for x in t)
    return sum(x.fit_frames for x in t) / seconds if seconds > 0 else math.nan


def _value(runs: Sequence[Run], key: str) -> float:
    """The value of one condition × setting: the mean over its done runs (usually one)."""
    return nanmean(r.metrics[key] for r in runs)


def compare_settings(
    runs: Runs, baseline: str, tolerances: Mapping[str, float] | None = None
) -> list[Comparison]:
    """Each non-baseline setting against ``baseline``, per motion and over all motions.

    For every condition (scene, motion, rig, noise σ, seed) with a done run of both settings the
    change (setting − baseline) of each compared metric is taken, and the changes are averaged
    over the conditions of the motion (``"all"``: over every condition). A metric *helps* when its
    mean change is below −tolerance, *hurts* when above +tolerance.

    Args:
        runs: from :func:`read_runs`.
        baseline: the setting compared against (must be one of the runs' settings).
        tolerances: per metric key (see :data:`DEFAULT_TOLERANCES`), in shown units (percentage
            points, degrees, millimetres); defaults to :data:`DEFAULT_TOLERANCES`.

    Returns:
        One :class:`Comparison` per (motion, setting), motions by name then ``"all"``.
    """
    tol = {**DEFAULT_TOLERANCES, **(tolerances or {})}
    done: dict[tuple[tuple[str, ...], str], list[Run]] = {}
    conditions: dict[str, set[tuple[str, ...]]] = {}
    present = {(r.condition, r.setting) for r in runs.runs}
    for r in runs.runs:
        conditions.setdefault(r.motion, set()).add(r.condition)
        if r.status == "done":
            done.setdefault((r.condition, r.setting), []).append(r)
    out = []
    for setting in runs.settings(baseline)[1:] if baseline in runs.settings() else []:
        for motion in [*runs.motions(), "all"]:
            conds = sorted(
                set().union(*conditions.values()) if motion == "all" else conditions[motion]
            )
            pairs = [c for c in conds if (c, setting) in done and (c, baseline) in done]
            tried = [c for c in conds if (c, setting) in present or (c, baseline) in present]
            deltas, verdicts = {}, {}
            for key, _label, _unit, scale, _dec in _PAIRED:
                d = nanmean(
                    scale * (_value(done[(c, setting)], key) - _value(done[(c, baseline)], key))
                    for c in pairs
                )
                deltas[key] = d
                if not math.isfinite(d):
                    verdicts[key] = "n/a"
                elif d < -tol[key]:
                    verdicts[key] = "helps"
                elif d > tol[key]:
                    verdicts[key] = "hurts"
                else:
                    verdicts[key] = "no clear change"
            v = set(verdicts.values())
            if not pairs or v == {"n/a"}:
                verdict = "n/a"
            elif "helps" in v and "hurts" in v:
                verdict = "mixed"
            elif "helps" in v:
                verdict = "helps"
            elif "hurts" in v:
                verdict = "hurts"
            else:
                verdict = "no clear change"
            out.append(
                Comparison(
                    motion,
                    setting,
                    baseline,
                    len(pairs),
                    deltas,
                    verdicts,
                    verdict,
                    unpaired=len(tried) - len(pairs),
                )
            )
    return out


# --------------------------------------------------------------------------------------------
# Document: a list of blocks rendered to Markdown and to HTML


@dataclass
class _Doc:
    blocks: list[tuple[Any, ...]] = field(default_factory=list)

    def h(self, level: int, text: str) -> None:
        self.blocks.append(("h", level, text))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def ul(self, items: Sequence[str]) -> None:
        if items:
            self.blocks.append(("ul", list(items)))

    def table(self, header: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
        self.blocks.append(("table", list(header), [list(r) for r in rows]))

    def figure(self, name: str, caption: str) -> None:
        self.blocks.append(("fig", name, caption))


def _md_cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _to_markdown(doc: _Doc) -> str:
    out = []
    for b in doc.blocks:
        if b[0] == "h":
            out.append("#" * b[1] + " " + b[2])
        elif b[0] == "p":
            out.append(b[1])
        elif b[0] == "ul":
            out.append("\n".join(f"* {_md_cell(i)}" for i in b[1]))
        elif b[0] == "table":
            lines = ["| " + " | ".join(_md_cell(c) for c in b[1]) + " |"]
            lines.append("|" + "---|" * len(b[1]))
            lines += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in b[2]]
            out.append("\n".join(lines))
        elif b[0] == "fig":
            out.append(f"![{b[2]}](report/{b[1]})")
    return "\n\n".join(out) + "\n"


def _inline_html(text: str) -> str:
    text = re.sub(r"`([^`]*)`", r"<code>\1</code>", html.escape(str(text), quote=False))
    return re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", text)


_CSS = (
    "body{font-family:sans-serif;max-width:70em;margin:2em auto;padding:0 1em;color:#222}"
    "table{border-collapse:collapse;margin:1em 0;font-size:90%}"
    "th,td{border:1px solid #bbb;padding:.25em .6em;text-align:left}th{background:#eee}"
    "img{max-width:100%}figure{margin:1.5em 0}figcaption{color:#555;font-size:90%}"
    "code{background:#f3f3f3;padding:0 .2em}"
)


def _to_html(doc: _Doc, title: str, images: Mapping[str, bytes]) -> str:
    out = [
        "<!DOCTYPE html>",
        '<html lang="en">',
        '<head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title>",
        f"<style>{_CSS}</style></head>",
        "<body>",
    ]
    for b in doc.blocks:
        if b[0] == "h":
            out.append(f"<h{b[1]}>{_inline_html(b[2])}</h{b[1]}>")
        elif b[0] == "p":
            out.append(f"<p>{_inline_html(b[1])}</p>")
        elif b[0] == "ul":
            out.append("<ul>" + "".join(f"<li>{_inline_html(i)}</li>" for i in b[1]) + "</ul>")
        elif b[0] == "table":
            head = "".join(f"<th>{_inline_html(c)}</th>" for c in b[1])
            body = "".join(
                "<tr>" + "".join(f"<td>{_inline_html(c)}</td>" for c in r) + "</tr>" for r in b[2]
            )
            out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        elif b[0] == "fig":
            data = base64.b64encode(images[b[1]]).decode("ascii")
            alt = html.escape(b[2])
            out.append(
                f'<figure><img alt="{alt}" src="data:image/png;base64,{data}">'
                f"<figcaption>{_inline_html(b[2])}</figcaption></figure>"
            )
    out += ["</body>", "</html>"]
    return "\n".join(out) + "\n"


def _fmt(x: float, decimals: int) -> str:
    return f"{x:.{decimals}f}" if math.isfinite(x) else "n/a"


def _signed(x: float, decimals: int) -> str:
    if not math.isfinite(x):
        return "n/a"
    return f"{x if round(x, decimals) else 0.0:+.{decimals}f}"  # no "-0.0"


def _n(count: int, noun: str) -> str:
    return f"{count} {noun}" + ("" if count == 1 else "s")


# --------------------------------------------------------------------------------------------
# Report sections


def _header(doc: _Doc, runs: Runs, baseline: str, requested: str) -> None:
    doc.h(1, f"Experiment report: {runs.name}")
    if runs.description:
        doc.p(" ".join(runs.description.split()))
    if not runs.runs:
        doc.p("summary.csv lists no runs yet.")
        return
    conditions = sorted({r.condition for r in runs.runs})
    settings = runs.settings(baseline)
    doc.p(
        f"{len(runs.runs)} runs: {runs.count('done')} done, {runs.count('failed')} failed, "
        f"{runs.count('pending')} pending — {len(conditions)} scenes × {len(settings)} settings "
        f"({', '.join(f'`{s}`' for s in settings)}). Baseline for comparisons: `{baseline}`."
    )
    if requested != baseline:
        doc.p(
            f"The requested baseline `{requested}` is not among the settings; using `{baseline}`."
        )
    status: dict[tuple[tuple[str, ...], str], list[str]] = {}
    for r in runs.runs:
        status.setdefault((r.condition, r.setting), []).append(r.status)
    rows = [[*c, *(", ".join(status.get((c, s), ["—"])) for s in settings)] for c in conditions]
    doc.table(["scene", "motion", "rig", "noise σ", "seed", *settings], rows)
    if runs.override_keys:
        rows = []
        for s in settings:
            vals = [
                sorted({dict(r.overrides)[k] for r in runs.runs if r.setting == s})
                for k in runs.override_keys
            ]
            rows.append([s, *(", ".join(f"`{x}`" if x else "—" for x in v) for v in vals)])
        doc.p("Overrides of each setting:")
        doc.table(["setting", *runs.override_keys], rows)


def _setting_table(doc: _Doc, runs: Runs, settings: Sequence[str]) -> None:
    doc.h(2, "Per setting (over all scenes)")
    doc.p(
        "Over done runs: inverted frames are the mean of the runs' rates; errors are the median "
        "of the runs' medians; flexed = frames with true elbow flexion ≥ 30°; fit rate = fitted "
        "frames / fit seconds."
    )
    rows = []
    for s in settings:
        rs = [r for r in runs.runs if r.setting == s]
        d = [r for r in rs if r.status == "done"]
        m = {k: [r.metrics[k] for r in d] for k in METRIC_COLUMNS}
        rows.append(
            [
                f"`{s}`",
                str(len(d)),
                str(sum(r.status == "failed" for r in rs)),
                str(sum(r.status == "pending" for r in rs)),
                _fmt(100 * nanmean(m["inverted_fraction"]), 1),
                _fmt(100 * nanmean(m["inverted_fraction_flexed"]), 1),
                _fmt(nanmedian(m["twist_error_deg_median"]), 2),
                _fmt(nanmedian(m["twist_error_deg_median_flexed"]), 2),
                _fmt(nanmedian(m["elbow_error_mm_median"]), 2),
                _fmt(nanmedian(m["wrist_error_mm_median"]), 2),
                _fmt(nanmedian(m["wrist_error_mm_p95"]), 2),
                _fmt(_fit_rate(d), 1),
            ]
        )
    doc.table(
        [
            "setting",
            "done",
            "failed",
            "pending",
            "inverted (%)",
            "inverted, flexed (%)",
            "twist median (°)",
            "twist median, flexed (°)",
            "elbow median (mm)",
            "wrist median (mm)",
            "wrist p95 (mm)",
            "fit rate (frames/s)",
        ],
        rows,
    )


def _motion_tables(doc: _Doc, runs: Runs, settings: Sequence[str]) -> None:
    doc.h(2, "Per motion and setting")
    doc.p("A cell marked (k/n done) has only k of its n runs done.")
    for title, key, scale, agg in (
        ("Inverted frames, mean over scenes (%)", "inverted_fraction", 100.0, nanmean),
        ("Wrist error, median of the runs' medians (mm)", "wrist_error_mm_median", 1.0, nanmedian),
    ):
        rows = []
        for motion in runs.motions():
            row = [motion]
            for s in settings:
                rs = [r for r in runs.runs if r.motion == motion and r.setting == s]
                d = [r for r in rs if r.status == "done"]
                cell = _fmt(scale * agg(r.metrics[key] for r in d), 1 if scale != 1 else 2)
                if len(d) < len(rs):
                    cell += f" ({len(d)}/{len(rs)} done)"
                row.append(cell if rs else "—")
            rows.append(row)
        doc.h(3, title)
        doc.table(["motion", *(f"`{s}`" for s in settings)], rows)


#: The upper-body columns of :func:`_upper_tables`: key, header, scale, decimals, aggregate.
_UPPER_COLUMNS = (
    ("half_turn_rate", "half-turn (%)", 100.0, 1, "mean"),
    ("backwards_elbow_rate", "backwards elbow (%)", 100.0, 1, "mean"),
    ("mpjpe_mm_mean", "MPJPE (mm)", 1.0, 1, "mean"),
    ("right_twist_deg_median", "right twist median (°)", 1.0, 1, "median"),
    ("left_twist_deg_median", "left twist median (°)", 1.0, 1, "median"),
    ("thorax_position_mm_median", "thorax (mm)", 1.0, 1, "median"),
    ("thorax_orientation_deg_median", "thorax (°)", 1.0, 1, "median"),
    ("sizes_max_abs_percent", "largest size error (%)", 1.0, 1, "median"),
)


def _upper_tables(doc: _Doc, runs: Runs, settings: Sequence[str]) -> None:
    """The upper-body runs per setting and per motion × setting (the flat columns of
    :data:`armtrack.tracker.experiments.report_data.UPPER_METRIC_COLUMNS`)."""
    doc.h(2, "Upper body, per setting and motion")
    doc.p(
        "Over done runs: rates and MPJPE are means over the runs, the other errors medians of "
        "the runs' values; half-turn: twist error > 90° on frames with true flexion ≥ 30°; "
        "backwards elbow: fitted flexion < −10°; fit rate = fitted frames / fit seconds."
    )
    header = ["motion", "setting", "done", *(c[1] for c in _UPPER_COLUMNS), "fit rate (frames/s)"]
    rows = []
    for motion in ["(all)", *runs.motions()]:
        for s in settings:
            d = [
                r
                for r in runs.runs
                if r.setting == s and r.status == "done" and motion in ("(all)", r.motion)
            ]
            if not d:
                continue
            row = [motion, f"`{s}`", str(len(d))]
            for key, _, scale, dec, agg in _UPPER_COLUMNS:
                vals = [r.metrics.get(key, math.nan) for r in d]
                v = nanmean(vals) if agg == "mean" else nanmedian(vals)
                row.append(_fmt(scale * v, dec))
            row.append(_fmt(_fit_rate(d), 2))
            rows.append(row)
    doc.table(header, rows)


def _describe(c: Comparison) -> str:
    parts: dict[str, list[str]] = {"helps": [], "hurts": [], "no clear change": []}
    for key, label, unit, _scale, dec in _PAIRED:
        if c.verdicts[key] in parts:
            sep = "" if unit == "°" else " "
            parts[c.verdicts[key]].append(f"{label} {_signed(c.deltas[key], dec)}{sep}{unit}")
    where = "over all motions" if c.motion == "all" else f"on {c.motion}"
    text = (
        f"`{c.setting}` vs `{c.baseline}` {where} ({_n(c.pairs, 'paired scene')}): **{c.verdict}**"
    )
    clauses = []
    if parts["helps"]:
        clauses.append("better " + ", ".join(parts["helps"]))
    if parts["hurts"]:
        clauses.append("worse " + ", ".join(parts["hurts"]))
    if parts["no clear change"]:
        clauses.append("within tolerance " + ", ".join(parts["no clear change"]))
    text += (" — " + "; ".join(clauses) + ".") if clauses else "."
    if c.unpaired:
        text += f" {_n(c.unpaired, 'scene')} without a done run of both settings left out."
    return text


def _helps_section(
    doc: _Doc, comparisons: Sequence[Comparison], baseline: str, tol: Mapping[str, float]
) -> None:
    doc.h(2, "Does the prior help?")
    if not comparisons:
        doc.p(f"Only one setting (`{baseline}`): nothing to compare.")
        return
    tol_text = ", ".join(
        f"{label} {tol[key]:g}{'' if unit == '°' else ' '}{unit}"
        for key, label, unit, _s, _d in _PAIRED
    )
    doc.p(
        f"Change against `{baseline}`, paired per scene (same scene, rig, noise and seed; "
        "setting − baseline, averaged over the paired scenes); negative is better. A change "
        f"counts only beyond the tolerance ({tol_text})."
    )
    header = ["motion", "setting", "pairs"]
    header += [f"Δ {label} ({unit})" for _k, label, unit, _s, _d in _PAIRED]
    rows = [
        [c.motion, f"`{c.setting}`", str(c.pairs)]
        + [_signed(c.deltas[k], d) for k, _l, _u, _s, d in _PAIRED]
        + [c.verdict]
        for c in comparisons
    ]
    doc.table([*header, "verdict"], rows)
    sentences = [_describe(c) for c in comparisons if c.pairs]
    if sentences:
        doc.ul(sentences)
    else:
        doc.p("No scene has a done run of both the baseline and another setting yet.")


def _speed_section(doc: _Doc, runs: Runs, settings: Sequence[str]) -> None:
    doc.h(2, "Speed per stage")
    doc.p(
        "Seconds per frame, mean over done runs with timings (render and stereo are shared by "
        "the settings of a scene; 0 when pre-rendered or cached)."
    )
    rows = []
    for s in settings:
        t = [r.timing for r in runs.runs if r.setting == s and r.status == "done" and r.timing]
        rows.append(
            [f"`{s}`", str(len(t))]
            + [_fmt(nanmean(x.seconds_per_frame(st) for x in t), 3) for st in STAGES]
            + [_fmt(nanmean(x.attempts for x in t), 2)]
        )
    doc.table(["setting", "runs", *(f"{st} (s/frame)" for st in STAGES), "attempts (mean)"], rows)


def _problems_section(doc: _Doc, runs: Runs) -> None:
    failed = [r for r in runs.runs if r.status == "failed"]
    doc.h(2, "Failed runs")
    if failed:
        doc.table(
            ["run", "scene", "setting", "error"],
            [
                [f"`{r.run_id}`", r.scene, f"`{r.setting}`", r.error or "(no message)"]
                for r in failed
            ],
        )
    else:
        doc.p("None.")
    pending = [r.run_id for r in runs.runs if r.status == "pending"]
    if pending:
        doc.h(2, "Pending runs")
        doc.p(", ".join(f"`{p}`" for p in pending))
    no_pf = [
        r for r in runs.runs if r.status == "done" and r.per_frame is None and r.per_frame_problem
    ]
    if no_pf:
        doc.h(2, "Runs without per-frame data")
        doc.p("Counted in the tables from summary.csv, left out of the per-frame figures.")
        doc.ul([f"`{r.run_id}`: {r.per_frame_problem}" for r in no_pf])
    other = [w for w in runs.warnings if not w.startswith("run ")]
    if other:
        doc.h(2, "Notes")
        doc.ul(other)


# --------------------------------------------------------------------------------------------
# Entry point


def build_report(
    runs_dir: str | Path,
    *,
    baseline: str = "none",
    formats: Sequence[str] = ("md", "html"),
    tolerances: Mapping[str, float] | None = None,
) -> list[Path]:
    """Write the report of a RUNS folder: ``report.md``, ``report.html`` and ``report/*.png``.

    Contents: the experiment's name, description and run counts with a scene × setting status
    grid; a table per setting (over all scenes) and per motion and setting; "Does the prior
    help?" — each setting against the baseline per motion, paired per scene, with a verdict;
    figures of the per-frame error distributions, the inverted-frame rate per motion, twist
    error against true flexion and time per frame by stage; the failed runs with their error.
    Every file is written atomically; figures that cannot be drawn (no data) are left out and a
    stale copy from an earlier report is removed.

    Args:
        runs_dir: the RUNS folder written by ``armtrack batch``.
        baseline: the setting compared against; the first setting by name when it is absent.
        formats: which of ``"md"`` and ``"html"`` to write (the figures are always written).
        tolerances: changes smaller than these are "no clear change" (see
            :data:`DEFAULT_TOLERANCES`).

    Returns:
        The paths written: the reports in ``formats`` order, then the figures.

    Raises:
        ReportError: ``summary.csv`` is missing or corrupt (see :func:`read_runs`).
        ValueError: an unknown format.
    """
    unknown = [f for f in formats if f not in ("md", "html")]
    if unknown:
        raise ValueError(
            f"formats: expected 'md' and/or 'html', got {', '.join(map(repr, unknown))}"
        )
    runs_dir = Path(runs_dir)
    runs = read_runs(runs_dir)
    all_settings = runs.settings()
    requested = baseline
    if baseline not in all_settings and all_settings:
        baseline = all_settings[0]
    settings = runs.settings(baseline)
    tol = {**DEFAULT_TOLERANCES, **(tolerances or {})}

    figures: dict[str, bytes] = {}
    captions = {
        "errors_by_setting.png": "Per-frame twist, elbow and wrist errors per setting "
        "(boxes: quartiles; whiskers: 1.5 IQR; dashed: 90° twist, inverted)",
        "inverted_by_motion.png": "Inverted-frame rate per setting and motion",
        "twist_vs_flexion.png": "Twist error against true elbow flexion, per frame, with binned "
        "medians per setting (dotted: the 30° flexed threshold)",
        "speed_by_stage.png": "Seconds per frame by stage (render, stereo, fit) per setting",
    }
    if runs.runs:
        for name, fn in zip(
            _FIGURES, (errors_figure, inverted_figure, twist_figure, speed_figure), strict=True
        ):
            png = fn(runs, settings)
            if png is not None:
                figures[name] = png

    doc = _Doc()
    _header(doc, runs, baseline, requested)
    upper = any(
        math.isfinite(r.metrics.get("mpjpe_mm_mean", math.nan))
        for r in runs.runs
        if r.status == "done"
    )
    if runs.runs and upper:
        _upper_tables(doc, runs, settings)
    elif runs.runs:
        _setting_table(doc, runs, settings)
        _motion_tables(doc, runs, settings)
        _helps_section(doc, compare_settings(runs, baseline, tol), baseline, tol)
    if runs.runs:
        if any(r.timing for r in runs.runs if r.status == "done"):
            _speed_section(doc, runs, settings)
        if figures:
            doc.h(2, "Figures")
            for name in _FIGURES:
                if name in figures:
                    doc.figure(name, captions[name])
    _problems_section(doc, runs)

    written: list[Path] = []
    fig_dir = runs_dir / "report"
    fig_paths = []
    for name in _FIGURES:
        path = fig_dir / name
        if name in figures:
            with atomic_write(path, "wb") as f:
                f.write(figures[name])
            fig_paths.append(path)
        elif path.exists():
            path.unlink()
    for fmt in formats:
        path = runs_dir / f"report.{fmt}"
        text = _to_markdown(doc) if fmt == "md" else _to_html(doc, runs.name, figures)
        with atomic_write(path, "w", newline="\n") as f:
            f.write(text)
        written.append(path)
    return written + fig_paths
