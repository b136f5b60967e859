"""The batch's results on disk: each task's ``result.json``, ``plan.json``, and the summary.

:func:`write_summary` turns the task folders of a RUNS folder
(:mod:`armtrack.tracker.experiments.batch`) into ``summary.csv`` (deterministic: labels, status,
metrics, errors) and ``timings.csv`` (seconds per stage); :mod:`armtrack.tracker.experiments.report_data`
reads them back.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from armtrack.fileio import atomic_write
from armtrack.tracker.experiments.backends import BatchError
from armtrack.tracker.experiments.experiment import Plan, Task
from armtrack.tracker.experiments.report_data import (
    LEADING_COLUMNS,
    METRIC_COLUMNS,
    summary_values,
)
from armtrack.tracker.experiments.report_data import TIMING_COLUMNS as _TIMING_VALUE_COLUMNS

__all__ = [
    "LABEL_COLUMNS",
    "METRIC_COLUMNS",
    "RESULT_FILE",
    "TIMING_COLUMNS",
    "read_plan",
    "read_result",
    "summary_rows",
    "write_summary",
]

RESULT_FILE = "result.json"

#: Label columns of ``summary.csv`` after ``run_id``; the metric columns (``METRIC_COLUMNS``,
#: copied from each run's ``metrics.json``) come after ``status``: the contract that
#: :mod:`armtrack.tracker.experiments.report_data` reads.
LABEL_COLUMNS = LEADING_COLUMNS[1:]
#: Columns of ``timings.csv``.
TIMING_COLUMNS = ("run_id", "scene", "setting", *_TIMING_VALUE_COLUMNS)


def read_result(folder: str | Path) -> dict[str, Any] | None:
    """A task folder's ``result.json`` (``None`` when absent or unreadable: not done)."""
    try:
        data = json.loads((Path(folder) / RESULT_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("status") in ("done", "failed") else None


def read_plan(runs_dir: str | Path) -> dict[str, Any]:
    """``RUNS/plan.json`` as written by :func:`run_batch`.

    Raises:
        BatchError: missing or unreadable (not a RUNS folder of ``armtrack batch``).
    """
    p = Path(runs_dir) / "plan.json"
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BatchError(
            f"{p} not found: {runs_dir} is not a RUNS folder of 'armtrack batch' (run "
            "'armtrack batch EXPERIMENT.yaml -o RUNS' first)"
        ) from None
    except (OSError, ValueError) as err:
        raise BatchError(f"{p}: unreadable ({err}); run the batch again to rewrite it") from None
    if doc.get("format") != "armtrack-batch-plan":
        raise BatchError(f"{p}: not an armtrack batch plan")
    return doc


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    if isinstance(v, list | dict):
        return json.dumps(v)
    return str(v)


def summary_rows(
    tasks: Sequence[Task], override_keys: Sequence[str], runs_dir: str | Path
) -> tuple[list[str], list[list[str]], list[list[str]]]:
    """The summary's header and rows, and the timing rows, from the run folders on disk.

    Returns:
        ``(summary header, summary rows, timing rows)``, rows sorted by run id; cells as text.
    """
    runs = Path(runs_dir)
    by_id = {t.id: t for t in tasks}
    header = ["run_id", *LABEL_COLUMNS, *override_keys, "status", *METRIC_COLUMNS, "error"]
    rows, timing = [], []
    cache: dict[str, dict[str, Any] | None] = {}

    def info_of(task: Task) -> dict[str, Any]:
        """A dependency's ``result.json`` "info" (read once: several runs share a scene)."""
        if task.id not in cache:
            cache[task.id] = read_result(runs / task.out)
        return dict((cache[task.id] or {}).get("info") or {})

    for t in sorted((t for t in tasks if t.kind == "track"), key=lambda t: t.id):
        result = read_result(runs / t.out)
        status = "pending" if result is None else result["status"]
        metrics: dict[str, Any] = {}
        if status == "done":
            with contextlib.suppress(OSError, ValueError):
                metrics = json.loads((runs / t.out / "metrics.json").read_text(encoding="utf-8"))
            if "mpjpe_mm" in metrics:  # an upper-body run: its flat headline values
                metrics = {**metrics, **summary_values(metrics)}
        row = [t.id, *(t.label.get(k) for k in LABEL_COLUMNS)]
        row += [t.label.get(k) for k in override_keys]
        row += [status, *(metrics.get(k) for k in METRIC_COLUMNS)]
        row.append((result or {}).get("error") if status == "failed" else None)
        rows.append([_cell(v) for v in row])
        info = dict((result or {}).get("info") or {})
        stage: dict[str, Any] = {}
        for d in t.deps:
            dep = by_id.get(d)
            if dep is None:
                continue
            dep_info = info_of(dep)
            if dep.kind == "clouds":
                stage["stereo_s"] = dep_info.get("stereo_s")
                stage["stereo_frames"] = dep_info.get("stereo_frames")
                for d2 in dep.deps:
                    r = by_id.get(d2)
                    if r is not None and r.kind == "render":
                        ri = info_of(r)
                        stage["render_s"] = ri.get("render_s")
                        stage["render_frames"] = ri.get("render_frames")
        fit_s, fit_frames = info.get("fit_s"), info.get("fit_frames")
        fps = fit_frames / fit_s if fit_s and fit_frames else None
        timing.append(
            [
                _cell(v)
                for v in (
                    t.id,
                    t.label.get("scene"),
                    t.label.get("setting"),
                    stage.get("render_s", 0.0),
                    stage.get("render_frames", 0),
                    stage.get("stereo_s"),
                    stage.get("stereo_frames"),
                    fit_s,
                    fit_frames,
                    fps,
                    (result or {}).get("attempts"),
                )
            ]
        )
    return header, rows, timing


def _write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    with atomic_write(path) as f:
        f.write(buf.getvalue())


def write_summary(plan: Plan | Mapping[str, Any], runs_dir: str | Path) -> Path:
    """Write ``RUNS/summary.csv`` and ``RUNS/timings.csv`` from the run folders (atomically).

    ``plan`` is a :class:`armtrack.tracker.experiments.experiment.Plan` or the content of ``RUNS/plan.json``.
    The summary holds only deterministic values (labels, status, metrics, errors), so the same
    experiment gives the same file whatever the backend or the interruptions; the seconds go to
    ``timings.csv``.

    Returns:
        The path of ``summary.csv``.
    """
    runs = Path(runs_dir)
    if isinstance(plan, Plan):
        tasks, keys = list(plan.tasks), list(plan.override_keys)
    else:
        tasks = [Task.from_dict(d) for d in plan["tasks"]]
        keys = list(plan["override_keys"])
    header, rows, timing = summary_rows(tasks, keys, runs)
    _write_csv(runs / "summary.csv", header, rows)
    _write_csv(runs / "timings.csv", TIMING_COLUMNS, timing)
    return runs / "summary.csv"
