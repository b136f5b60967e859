"""``armtrack batch`` and ``armtrack report``: many tracking runs from one experiment file.

    armtrack batch EXPERIMENT.yaml -o RUNS/ [--backend local|ray] [--address ADDR]
                   [--workers N] [--threads-per-task N] [--retry N] [--only-failed] [--dry-run]
    armtrack report RUNS/ [--baseline SETTING]

``batch`` validates the whole experiment before anything starts (one clear error otherwise),
then renders, computes the stereo clouds, tracks and scores every (scene, setting) pair that is
not done yet, with a progress bar; it can be stopped at any moment (Ctrl-C, or killed) and run
again to resume. At the end it writes ``RUNS/summary.csv``, ``RUNS/timings.csv`` and the report
(``RUNS/report.md``, ``RUNS/report.html``). ``report`` rebuilds the summary and the report from
the run folders. Layout and semantics: :mod:`armtrack.tracker.experiments.batch`, :mod:`armtrack.tracker.experiments.experiment`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["batch", "plan_settings", "register", "report"]

DEFAULT_EXPERIMENT = "experiments/limits_ablation.yaml"


def _build_report(runs_dir: Path, baseline: str | None) -> list[Path]:
    from armtrack.tracker.experiments.report import build_report

    kwargs: dict[str, Any] = {} if baseline is None else {"baseline": baseline}
    return list(build_report(runs_dir, **kwargs))


def batch(
    experiment: Annotated[
        Path | None,
        typer.Argument(help="Experiment YAML (default: configs/experiments/limits_ablation.yaml)."),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="RUNS folder (default: results/batch/<experiment>)."),
    ] = None,
    backend: Annotated[
        str, typer.Option("--backend", help="local (process pool) or ray.")
    ] = "local",
    address: Annotated[
        str | None,
        typer.Option("--address", help="Ray cluster address (ray only; default: a local one)."),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option("--workers", "-j", help="Tasks at once (default: the CPUs available)."),
    ] = None,
    threads_per_task: Annotated[
        int, typer.Option("--threads-per-task", help="torch/OpenCV threads in each task.")
    ] = 1,
    retry: Annotated[
        int, typer.Option("--retry", help="Retries of a failed task within this run.")
    ] = 0,
    only_failed: Annotated[
        bool, typer.Option("--only-failed", help="Run only the tasks that failed before.")
    ] = False,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Validate and print the plan; run nothing.")
    ] = False,
    no_report: Annotated[
        bool, typer.Option("--no-report", help="Write summary.csv only, not the report.")
    ] = False,
) -> None:
    """Run every (scene, setting) pair of an experiment; resumable; summary and report."""
    from rich.table import Table
    from tqdm import tqdm

    from armtrack.cli_support import fail, stderr, user_errors
    from armtrack.resources import config_file, default_path

    with user_errors():
        from armtrack.tracker.experiments.batch import (
            BACKENDS,
            BatchError,
            BatchInterrupted,
            run_batch,
            task_state,
        )
        from armtrack.tracker.experiments.experiment import load_experiment, plan_experiment

        if backend not in BACKENDS:
            fail(f"--backend: expected local or ray, got {backend!r}")
        if address is not None and backend != "ray":
            fail("--address is for --backend ray")
        for name, v in (("--workers", workers), ("--threads-per-task", threads_per_task)):
            if v is not None and v < 1:
                fail(f"{name}: expected at least 1, got {v}")
        if retry < 0:
            fail(f"--retry: expected 0 or more, got {retry}")
        path = experiment if experiment is not None else config_file(DEFAULT_EXPERIMENT)
        exp = load_experiment(path)
        plan = plan_experiment(exp, path)
    runs = out if out is not None else default_path("results/batch") / exp.name
    console = stderr()
    kinds: dict[str, dict[str, int]] = {}
    for t in plan.tasks:
        k = kinds.setdefault(t.kind, {"done": 0, "failed": 0, "pending": 0})
        k[task_state(runs, t)] += 1
    table = Table(title=f"{exp.name}: {len(plan.runs)} runs → {runs}")
    for col in ("tasks", "done", "failed", "pending"):
        table.add_column(col, justify="right")
    for kind, c in kinds.items():
        table.add_row(kind, str(c["done"]), str(c["failed"]), str(c["pending"]))
    console.print(table)
    if dry_run:
        return

    bar = tqdm(total=0, desc=f"batch {exp.name}", unit="task", disable=None)
    counts = {"done": 0, "failed": 0, "retry": 0}

    def on_event(event: str, task: Any, result: Any) -> None:
        if event == "start":
            bar.total += 1
            bar.refresh()
            return
        counts[event] = counts.get(event, 0) + 1
        if event != "retry":
            bar.update(1)
        bar.set_postfix_str(
            f"done {counts['done']} failed {counts['failed']} ({task.kind} {task.id[:28]})"
        )

    try:
        result = run_batch(
            plan,
            runs,
            backend=backend,
            address=address,
            workers=workers,
            threads_per_task=threads_per_task,
            retry=retry,
            only_failed=only_failed,
            experiment_text=path.read_text(encoding="utf-8"),
            on_event=on_event,
        )
    except BatchError as err:
        bar.close()
        fail(str(err))
    except KeyboardInterrupt as err:  # Ctrl-C (exit 130) or SIGTERM (BatchInterrupted, 143)
        bar.close()
        typer.echo(
            f"\ninterrupted: finished tasks are kept in {runs}; run the same command to resume",
            err=True,
        )
        raise typer.Exit(143 if isinstance(err, BatchInterrupted) else 130) from None
    bar.close()
    for task_id, err in result.failures:
        console.print(f"failed {task_id}: {err}", style="red", markup=False)
    report_files: list[Path] = []
    if not no_report:
        report_files = _build_report(runs, None)
    typer.echo(
        f"{runs}: {result.executed} task(s) run ({result.done} done, {result.failed} failed), "
        f"{result.skipped} skipped; runs {result.runs_done}/{result.runs} done, "
        f"{result.runs_failed} failed; {result.seconds:.1f} s"
    )
    typer.echo(f"summary: {result.summary_csv}")
    for p in report_files:
        if p.suffix in (".md", ".html"):
            typer.echo(f"report: {p}")
    if result.runs_failed and not only_failed:
        typer.echo(
            "a plain re-run retries the failures of the machine (a killed worker, a full disk) "
            "and those whose inputs changed; re-run the others with --only-failed (after "
            "fixing the cause)",
            err=True,
        )


def report(
    runs_dir: Annotated[Path, typer.Argument(help="A RUNS folder written by armtrack batch.")],
    baseline: Annotated[
        str | None,
        typer.Option("--baseline", help="Setting the others are compared to (default: none)."),
    ] = None,
) -> None:
    """Rebuild RUNS/summary.csv, timings.csv and the report from the run folders."""
    from armtrack.cli_support import fail, user_errors

    with user_errors():
        from armtrack.tracker.experiments.batch import BatchError, read_plan, write_summary

        try:
            plan = read_plan(runs_dir)
        except BatchError as err:
            fail(str(err))
        if baseline is not None:
            settings = plan_settings(plan)
            if baseline not in settings:
                fail(
                    f"--baseline {baseline!r}: no such setting in {runs_dir}; the settings are "
                    f"{', '.join(settings) or 'none'}"
                )
        summary = write_summary(plan, runs_dir)
        typer.echo(f"summary: {summary}")
        files = _build_report(runs_dir, baseline)
    for p in files:
        if p.suffix in (".md", ".html"):
            typer.echo(f"report: {p}")


def plan_settings(plan: dict[str, Any]) -> list[str]:
    """The setting names of a ``RUNS/plan.json`` (its track tasks' ``setting`` labels), sorted."""
    return sorted(
        {
            str(t.get("label", {}).get("setting"))
            for t in plan.get("tasks", [])
            if t.get("kind") == "track" and t.get("label", {}).get("setting") is not None
        }
    )


def register(app: typer.Typer) -> None:
    """Add ``armtrack batch`` and ``armtrack report`` to the app."""
    app.command("batch")(batch)
    app.command("report")(report)
