"""The experiment report: does the joint-limit prior help, where, and by how much.

``armtrack batch EXPERIMENT.yaml -o RUNS/`` tracks many (scene, setting) pairs and writes a RUNS
folder; :func:`build_report` turns it (finished or partly finished) into ``RUNS/report.md``,
``RUNS/report.html`` (self-contained: figures embedded as base64 PNGs) and the figures under
``RUNS/report/``. The layout read (written by the batch runner):

* ``summary.csv`` — one row per run: ``run_id, scene, motion, rig, noise_sigma, seed, setting``,
  one column per override key of the experiment (e.g. ``fit.prior``), ``status``
  (``done`` / ``failed`` / ``pending``), the metrics of :data:`METRIC_COLUMNS` (empty unless done)
  and ``error`` (``"Type: message"`` for failed runs);
* ``timings.csv`` — per run: the seconds and frames of the shared render and stereo tasks of its
  scene (0 s when pre-rendered or cached), the fit seconds, frames and rate, and the attempts;
* ``experiment.yaml`` — the experiment (``name:`` and ``description:`` at the top level);
* ``runs/<run_id>/metrics.json`` — :func:`tracker.track.sequence_metrics` output with
  ``per_frame`` lists (errors in degrees and millimetres per tracked frame).

Conventions. A *condition* is everything but the setting: (scene, motion, rig, noise σ, seed);
comparisons between settings are paired per condition (the same scene tracked with the baseline
setting and with another). Aggregates are over done runs: inverted-frame rates are means of the
runs' fractions (in %), errors are medians of the runs' medians, the fit rate is the total fitted
frames over the total fit seconds. Every error is lower-is-better, so a negative change is an
improvement. Settings are listed baseline first, then by name; motions and scenes by name. The
output depends only on the inputs (no timestamps), so rebuilding gives identical files.

This module imports neither torch nor open3d at import time; matplotlib is imported inside the
figure functions. Writing goes through :func:`limits.fileio.atomic_write` (imported when writing).
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import logging
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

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

log = logging.getLogger(__name__)

#: Columns of ``summary.csv`` before the override keys, in order.
LEADING_COLUMNS = ("run_id", "scene", "motion", "rig", "noise_sigma", "seed", "setting")
#: Metric columns of ``summary.csv`` (after ``status``); empty for failed and pending runs.
METRIC_COLUMNS = (
    "frames",
    "inverted_fraction",
    "inverted_fraction_flexed",
    "twist_error_deg_median",
    "twist_error_deg_p95",
    "twist_error_deg_median_flexed",
    "elbow_error_mm_median",
    "wrist_error_mm_median",
    "wrist_error_mm_p95",
    "elbow_flexion_error_deg_median",
)
STATUSES = ("done", "failed", "pending")
TIMING_COLUMNS = (
    "render_s",
    "render_frames",
    "stereo_s",
    "stereo_frames",
    "fit_s",
    "fit_frames",
    "fit_fps",
    "attempts",
)
PER_FRAME_KEYS = (
    "frame",
    "twist_error_deg",
    "elbow_error_mm",
    "wrist_error_mm",
    "elbow_flexion_deg",
    "true_elbow_flexion_deg",
)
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
_FLEXED_DEG = 30.0  # the flexed-frame threshold of sequence_metrics (for the scatter's marker line)


class ReportError(ValueError):
    """A RUNS folder cannot be reported on (missing or corrupt ``summary.csv``); says how to fix."""


@dataclass(frozen=True)
class Timing:
    """One run's row of ``timings.csv`` (seconds; NaN where empty)."""

    render_s: float
    render_frames: float
    stereo_s: float
    stereo_frames: float
    fit_s: float
    fit_frames: float
    fit_fps: float
    attempts: float

    def seconds_per_frame(self, stage: str) -> float:
        """Seconds per frame of ``stage`` (``render``, ``stereo``, ``fit``); 0 for a cached task."""
        s, n = getattr(self, f"{stage}_s"), getattr(self, f"{stage}_frames")
        if s == 0.0:
            return 0.0
        return s / n if n > 0 else math.nan


@dataclass(frozen=True)
class Run:
    """One row of ``summary.csv`` with its timings and per-frame errors (when available).

    Attributes:
        metrics: every :data:`METRIC_COLUMNS` value (NaN where empty); fractions in [0, 1],
            errors in degrees / millimetres.
        overrides: the experiment's override values of this run, ``(key, value)`` pairs.
        per_frame: ``metrics.json``'s ``per_frame`` lists as float arrays, or None when the file
            is missing or unreadable (``per_frame_problem`` says why).
    """

    run_id: str
    scene: str
    motion: str
    rig: str
    noise_sigma: str
    seed: str
    setting: str
    status: str
    metrics: Mapping[str, float]
    error: str = ""
    overrides: tuple[tuple[str, str], ...] = ()
    timing: Timing | None = None
    per_frame: Mapping[str, np.ndarray] | None = None
    per_frame_problem: str = ""

    @property
    def condition(self) -> tuple[str, str, str, str, str]:
        """The pairing key (all but the setting): ``(scene, motion, rig, noise_sigma, seed)``."""
        return (self.scene, self.motion, self.rig, self.noise_sigma, self.seed)


@dataclass(frozen=True)
class Runs:
    """A parsed RUNS folder: the experiment's name and description, runs sorted by ``run_id``."""

    runs_dir: Path
    name: str
    description: str
    override_keys: tuple[str, ...]
    runs: tuple[Run, ...]
    warnings: tuple[str, ...] = ()

    def settings(self, baseline: str | None = None) -> list[str]:
        """The settings, ``baseline`` first (when present), then by name."""
        names = sorted({r.setting for r in self.runs})
        if baseline in names:
            names.remove(baseline)
            names.insert(0, baseline)
        return names

    def motions(self) -> list[str]:
        """The motions, by name."""
        return sorted({r.motion for r in self.runs})

    def count(self, status: str) -> int:
        """How many runs have ``status``."""
        return sum(r.status == status for r in self.runs)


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
# Reading


def _fix_hint(runs_dir: Path) -> str:
    return (
        f"run `armtrack report {runs_dir}` to rebuild summary.csv from the run folders "
        f"(runs/<run_id>/), or re-run `armtrack batch` with `-o {runs_dir}`"
    )


def _float(text: str | None, what: str) -> float:
    text = (text or "").strip()
    if not text:
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{what}: expected a number or nothing, got {text!r}") from None


def _read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    rows = [r for r in rows if r]  # blank lines
    if not rows:
        raise ValueError("the file is empty (no header)")
    header = [h.strip() for h in rows[0]]
    for i, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise ValueError(
                f"line {i} has {len(r)} fields, the header has {len(header)} (truncated write?)"
            )
    return header, rows[1:]


def _read_summary(path: Path, runs_dir: Path) -> tuple[tuple[str, ...], list[dict[str, str]]]:
    if not path.is_file():
        raise ReportError(
            f"no summary.csv in {runs_dir}: expected {path}, which `armtrack batch` writes; "
            + _fix_hint(runs_dir)
        )
    try:
        header, rows = _read_csv(path)
    except (ValueError, csv.Error, UnicodeDecodeError) as e:
        raise ReportError(f"{path} is corrupt: {e}; " + _fix_hint(runs_dir)) from e
    required = (*LEADING_COLUMNS, "status", *METRIC_COLUMNS, "error")
    missing = [c for c in required if c not in header]
    if missing:
        raise ReportError(
            f"{path} is corrupt: expected columns {', '.join(required)} (overrides between "
            f"'setting' and 'status'), missing {', '.join(missing)}; " + _fix_hint(runs_dir)
        )
    if len(set(header)) != len(header):
        raise ReportError(f"{path} is corrupt: duplicate column names; " + _fix_hint(runs_dir))
    overrides = tuple(header[header.index("setting") + 1 : header.index("status")])
    records = [dict(zip(header, r, strict=True)) for r in rows]
    seen: set[str] = set()
    for i, rec in enumerate(records, start=2):
        rid, status = rec["run_id"].strip(), rec["status"].strip()
        if not rid:
            raise ReportError(f"{path} is corrupt: line {i} has no run_id; " + _fix_hint(runs_dir))
        if rid in seen:
            raise ReportError(
                f"{path} is corrupt: run_id {rid!r} appears twice; " + _fix_hint(runs_dir)
            )
        seen.add(rid)
        if status not in STATUSES:
            raise ReportError(
                f"{path} is corrupt: line {i} (run {rid!r}): expected status one of "
                f"{', '.join(STATUSES)}, got {status!r}; " + _fix_hint(runs_dir)
            )
    return overrides, records


def _read_timings(path: Path, warnings: list[str]) -> dict[str, Timing]:
    if not path.is_file():
        warnings.append("timings.csv is missing: the speed table and figure are left out.")
        return {}
    try:
        header, rows = _read_csv(path)
        missing = [c for c in ("run_id", *TIMING_COLUMNS) if c not in header]
        if missing:
            raise ValueError(f"missing columns {', '.join(missing)}")
        out: dict[str, Timing] = {}
        for i, r in enumerate(rows, start=2):
            rec = dict(zip(header, r, strict=True))
            out[rec["run_id"].strip()] = Timing(
                **{c: _float(rec[c], f"line {i}, column {c}") for c in TIMING_COLUMNS}
            )
        return out
    except (ValueError, csv.Error, UnicodeDecodeError) as e:
        warnings.append(
            f"timings.csv is unreadable ({e}): the speed table and figure are left out."
        )
        return {}


def _read_per_frame(path: Path) -> tuple[dict[str, np.ndarray] | None, str]:
    if not path.is_file():
        return None, "metrics.json is missing"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        pf = data["per_frame"]
        arrays = {k: np.asarray(pf[k], dtype=np.float64).reshape(-1) for k in PER_FRAME_KEYS}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        return None, f"metrics.json is unreadable ({type(e).__name__})"
    except (KeyError, TypeError, ValueError) as e:
        return None, f"metrics.json has no usable per_frame ({type(e).__name__}: {e})"
    if len({len(a) for a in arrays.values()}) != 1:
        return None, "metrics.json's per_frame lists differ in length"
    return arrays, ""


def _read_experiment(path: Path, runs_dir: Path, warnings: list[str]) -> tuple[str, str]:
    name, desc = runs_dir.name, ""
    if not path.is_file():
        warnings.append("experiment.yaml is missing: the folder name stands in for the name.")
        return name, desc
    import yaml

    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        warnings.append(f"experiment.yaml is unreadable ({type(e).__name__}).")
        return name, desc
    if isinstance(data, dict):
        name = str(data.get("name") or name)
        desc = str(data.get("description") or "").strip()
    return name, desc


def read_runs(runs_dir: str | Path) -> Runs:
    """Parse a RUNS folder written by ``armtrack batch`` (finished or partly finished).

    Failed and pending rows are kept (with NaN metrics); a done run whose ``metrics.json`` is
    missing or unreadable keeps its summary metrics and has ``per_frame=None`` with the reason in
    ``per_frame_problem``. A missing or unreadable ``timings.csv`` or ``experiment.yaml`` is noted
    in :attr:`Runs.warnings`, not raised.

    Args:
        runs_dir: the RUNS folder.

    Returns:
        The :class:`Runs`, runs sorted by ``run_id``.

    Raises:
        ReportError: ``summary.csv`` is missing or corrupt (unparsable, missing columns, ragged or
            duplicate rows, unknown status, non-numeric metric); the message names the fix.

    Example:
        >>> read_runs("/nonexistent/RUNS")  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        ReportError: no summary.csv in /nonexistent/RUNS ...
    """
    runs_dir = Path(runs_dir)
    summary = runs_dir / "summary.csv"
    if runs_dir.exists() and not runs_dir.is_dir():
        raise ReportError(f"{runs_dir} is not a folder: expected a RUNS folder of `armtrack batch`")
    override_keys, records = _read_summary(summary, runs_dir)
    warnings: list[str] = []
    timings = _read_timings(runs_dir / "timings.csv", warnings)
    name, desc = _read_experiment(runs_dir / "experiment.yaml", runs_dir, warnings)
    runs = []
    for i, rec in enumerate(records, start=2):
        rid = rec["run_id"].strip()
        try:
            metrics = {c: _float(rec[c], f"line {i}, column {c}") for c in METRIC_COLUMNS}
        except ValueError as e:
            raise ReportError(f"{summary} is corrupt: {e}; " + _fix_hint(runs_dir)) from e
        status = rec["status"].strip()
        per_frame, problem = None, ""
        if status == "done":
            per_frame, problem = _read_per_frame(runs_dir / "runs" / rid / "metrics.json")
            if problem:
                warnings.append(f"run {rid}: {problem}; it is left out of the per-frame figures.")
        runs.append(
            Run(
                run_id=rid,
                **{c: rec[c].strip() for c in LEADING_COLUMNS[1:]},
                status=status,
                metrics=metrics,
                error=" ".join(rec["error"].split()),
                overrides=tuple((k, rec[k].strip()) for k in override_keys),
                timing=timings.get(rid),
                per_frame=per_frame,
                per_frame_problem=problem,
            )
        )
    runs.sort(key=lambda r: r.run_id)
    for w in warnings:
        log.warning("%s: %s", runs_dir, w)
    return Runs(runs_dir, name, desc, override_keys, tuple(runs), tuple(warnings))


# --------------------------------------------------------------------------------------------
# Aggregation


def _nanmean(values: Iterable[float]) -> float:
    a = np.asarray([v for v in values if math.isfinite(v)], dtype=np.float64)
    return float(a.mean()) if a.size else math.nan


def _nanmedian(values: Iterable[float]) -> float:
    a = np.asarray([v for v in values if math.isfinite(v)], dtype=np.float64)
    return float(np.median(a)) if a.size else math.nan


def _fit_rate(runs: Sequence[Run]) -> float:
    """Total fitted frames / total fit seconds over runs with timings (frames/s)."""
    t = [r.timing for r in runs if r.timing is not None]
    t = [x for x in t if math.isfinite(x.fit_s) and math.isfinite(x.fit_frames)]
    seconds = sum(x.fit_s for x in t)
    return sum(x.fit_frames for x in t) / seconds if seconds > 0 else math.nan


def _value(runs: Sequence[Run], key: str) -> float:
    """The value of one condition × setting: the mean over its done runs (usually one)."""
    return _nanmean(r.metrics[key] for r in runs)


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
                d = _nanmean(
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
                _fmt(100 * _nanmean(m["inverted_fraction"]), 1),
                _fmt(100 * _nanmean(m["inverted_fraction_flexed"]), 1),
                _fmt(_nanmedian(m["twist_error_deg_median"]), 2),
                _fmt(_nanmedian(m["twist_error_deg_median_flexed"]), 2),
                _fmt(_nanmedian(m["elbow_error_mm_median"]), 2),
                _fmt(_nanmedian(m["wrist_error_mm_median"]), 2),
                _fmt(_nanmedian(m["wrist_error_mm_p95"]), 2),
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
        ("Inverted frames, mean over scenes (%)", "inverted_fraction", 100.0, _nanmean),
        ("Wrist error, median of the runs' medians (mm)", "wrist_error_mm_median", 1.0, _nanmedian),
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
            + [_fmt(_nanmean(x.seconds_per_frame(st) for x in t), 3) for st in _STAGES]
            + [_fmt(_nanmean(x.attempts for x in t), 2)]
        )
    doc.table(["setting", "runs", *(f"{st} (s/frame)" for st in _STAGES), "attempts (mean)"], rows)


_STAGES = ("render", "stereo", "fit")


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
    no_pf = [r for r in runs.runs if r.status == "done" and r.per_frame is None]
    if no_pf:
        doc.h(2, "Runs without per-frame data")
        doc.p("Counted in the tables from summary.csv, left out of the per-frame figures.")
        doc.ul([f"`{r.run_id}`: {r.per_frame_problem}" for r in no_pf])
    other = [w for w in runs.warnings if not w.startswith("run ")]
    if other:
        doc.h(2, "Notes")
        doc.ul(other)


# --------------------------------------------------------------------------------------------
# Figures (matplotlib, Agg; each returns PNG bytes or None when there is nothing to draw)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight", metadata={"Software": None})
    _plt().close(fig)
    return buf.getvalue()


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


def _errors_figure(runs: Runs, settings: Sequence[str]) -> bytes | None:
    data = {
        k: [_pooled(runs, s, k) for s in settings]
        for k in ("twist_error_deg", "elbow_error_mm", "wrist_error_mm")
    }
    if not any(a.size for a in data["twist_error_deg"]):
        return None
    plt = _plt()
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
    return _png(fig)


def _inverted_figure(runs: Runs, settings: Sequence[str]) -> bytes | None:
    groups = [*runs.motions(), "all"]
    values = np.full((len(settings), len(groups)), np.nan)
    for i, s in enumerate(settings):
        for j, g in enumerate(groups):
            d = [
                r.metrics["inverted_fraction"]
                for r in runs.runs
                if r.setting == s and r.status == "done" and g in ("all", r.motion)
            ]
            values[i, j] = 100 * _nanmean(d)
    if not np.isfinite(values).any():
        return None
    plt = _plt()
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
    return _png(fig)


def _twist_figure(runs: Runs, settings: Sequence[str]) -> bytes | None:
    pts = {
        s: (_pooled(runs, s, "true_elbow_flexion_deg"), _pooled(runs, s, "twist_error_deg"))
        for s in settings
    }
    allx = np.concatenate([p[0] for p in pts.values()])
    allx = allx[np.isfinite(allx)]
    if not allx.size:
        return None
    plt = _plt()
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
    return _png(fig)


def _speed_figure(runs: Runs, settings: Sequence[str]) -> bytes | None:
    values = np.zeros((len(_STAGES), len(settings)))
    for j, s in enumerate(settings):
        t = [r.timing for r in runs.runs if r.setting == s and r.status == "done" and r.timing]
        for i, st in enumerate(_STAGES):
            values[i, j] = _nanmean(x.seconds_per_frame(st) for x in t)
    if not np.isfinite(values).any():
        return None
    values = np.nan_to_num(values)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(settings) + 2), 3.6))
    x = np.arange(len(settings))
    bottom = np.zeros(len(settings))
    for i, (st, colour) in enumerate(zip(_STAGES, ("#8da0cb", "#66c2a5", "#fc8d62"), strict=True)):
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
    return _png(fig)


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
    from limits.fileio import atomic_write  # imports torch (via limits/__init__): write time only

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
            _FIGURES, (_errors_figure, _inverted_figure, _twist_figure, _speed_figure), strict=True
        ):
            png = fn(runs, settings)
            if png is not None:
                figures[name] = png

    doc = _Doc()
    _header(doc, runs, baseline, requested)
    if runs.runs:
        _setting_table(doc, runs, settings)
        _motion_tables(doc, runs, settings)
        _helps_section(doc, compare_settings(runs, baseline, tol), baseline, tol)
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
