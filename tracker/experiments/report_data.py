"""Reading a RUNS folder for the experiment report (:mod:`armtrack.tracker.experiments.report`).

``armtrack batch EXPERIMENT.yaml -o RUNS/`` writes a RUNS folder; :func:`read_runs` parses it
(finished or partly finished) into :class:`Runs`. The layout read (written by the batch runner):

* ``summary.csv`` — one row per run: ``run_id, scene, motion, rig, noise_sigma, seed, setting``,
  one column per override key of the experiment (e.g. ``fit.prior``), ``status``
  (``done`` / ``failed`` / ``pending``), the metrics of :data:`METRIC_COLUMNS` (empty unless done)
  and ``error`` (``"Type: message"`` for failed runs);
* ``timings.csv`` — per run: the seconds and frames of the shared render and stereo tasks of its
  scene (0 s when pre-rendered or cached), the fit seconds, frames and rate, and the attempts;
* ``experiment.yaml`` — the experiment (``name:`` and ``description:`` at the top level);
* ``runs/<run_id>/metrics.json`` — :func:`armtrack.tracker.fitting.sequence.sequence_metrics` output with
  ``per_frame`` lists (errors in degrees and millimetres per tracked frame).

Also here: the NaN-skipping mean and median shared by the report's tables and figures. This module
imports neither torch, open3d nor matplotlib; yaml is imported when ``experiment.yaml`` is read.
"""

from __future__ import annotations

import csv
import json
import logging
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "LEADING_COLUMNS",
    "METRIC_COLUMNS",
    "PER_FRAME_KEYS",
    "STAGES",
    "STATUSES",
    "TIMING_COLUMNS",
    "UPPER_METRIC_COLUMNS",
    "ReportError",
    "Run",
    "Runs",
    "Timing",
    "nanmean",
    "nanmedian",
    "read_runs",
    "summary_values",
]

# The logger of tracker.report, where read_runs lived before the split (keeps log filters working).
log = logging.getLogger("armtrack.tracker.experiments.report")

#: The flat headline values of an upper-body metrics dict (batch ``summary.csv`` columns), in
#: order: :func:`summary_values` names each after where it comes from.
UPPER_METRIC_COLUMNS = (
    "half_turn_rate",
    "backwards_elbow_rate",
    "mpjpe_mm_mean",
    "right_twist_deg_median",
    "left_twist_deg_median",
    "thorax_position_mm_median",
    "thorax_orientation_deg_median",
    "sizes_max_abs_percent",
)


def summary_values(metrics: Mapping[str, object]) -> dict[str, float | None]:
    """:data:`UPPER_METRIC_COLUMNS` → value of a :func:`armtrack.tracker.fitting.upper_metrics.upper_body_metrics` dict (``None``
    where it has none): ``half_turn`` and ``backwards_elbow`` rates, the mean MPJPE, each arm's
    median twist error, the thorax's median errors and the largest body-size error."""

    def get(*path: str) -> float | None:
        node: object = metrics
        for p in path:
            if not isinstance(node, Mapping) or p not in node:
                return None
            node = node[p]
        return None if node is None else float(node)  # type: ignore[arg-type]

    return {
        "half_turn_rate": get("half_turn", "rate"),
        "backwards_elbow_rate": get("backwards_elbow", "rate"),
        "mpjpe_mm_mean": get("mpjpe_mm", "mean"),
        "right_twist_deg_median": get("arms", "right", "twist_deg", "median"),
        "left_twist_deg_median": get("arms", "left", "twist_deg", "median"),
        "thorax_position_mm_median": get("thorax_position_mm", "median"),
        "thorax_orientation_deg_median": get("thorax_orientation_deg", "median"),
        "sizes_max_abs_percent": get("sizes", "max_abs_percent"),
    }


#: Columns of ``summary.csv`` before the override keys, in order.

LEADING_COLUMNS = ("run_id", "scene", "motion", "rig", "noise_sigma", "seed", "setting")
#: Metric columns of ``summary.csv`` (after ``status``); empty for failed and pending runs and
#: where the tracker does not state them (the single-arm columns first, then the upper body's).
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
    *UPPER_METRIC_COLUMNS,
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
#: The timed stages of a run, in pipeline order (see :meth:`Timing.seconds_per_frame`).
STAGES = ("render", "stereo", "fit")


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
        if "per_frame" not in data and "mpjpe_mm" in data:
            return None, ""  # an upper-body run: reported by its summary columns only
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
# Helpers shared by the report modules


def nanmean(values: Iterable[float]) -> float:
    """The mean of the finite ``values``; NaN when there is none."""
    a = np.asarray([v for v in values if math.isfinite(v)], dtype=np.float64)
    return float(a.mean()) if a.size else math.nan


def nanmedian(values: Iterable[float]) -> float:
    """The median of the finite ``values``; NaN when there is none."""
    a = np.asarray([v for v in values if math.isfinite(v)], dtype=np.float64)
    return float(np.median(a)) if a.size else math.nan
