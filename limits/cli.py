"""``armtrack limits ...``: fit, check, synth and eval (the CLI layer of :mod:`armtrack.limits`).

* ``armtrack limits fit INPUT [INPUT ...] -o MODEL.json`` — marker files (``.csv``, ``.c3d``,
  ``.trc``, ``.bvh``) → shoulder frames → a :class:`armtrack.limits.JointLimitModel`; several inputs are
  concatenated. The model's provenance records each input's path and SHA-256, how it was read,
  the resolved config and the package version.
* ``armtrack limits check MODEL.json POSES.csv -o RESULT.csv`` — one row per input frame,
  columns ``frame,valid,field,distance_deg,reason``; frames that cannot be evaluated (missing
  marker, straight elbow, bad quaternion) have empty ``valid``/``field``/``distance_deg`` and a
  ``reason``.
* ``armtrack limits synth -o DIR`` — a synthetic subject with a known range of motion.
* ``armtrack limits eval MODEL.json --truth DIR`` — the model beside three baselines fitted on
  the same trials, scored against the truth (:func:`armtrack.limits.evaluate.evaluate`).

Each command parses its options, calls a workflow of :mod:`armtrack.limits.workflows` and prints
the result; expected user mistakes print one red ``error: …`` line on stderr and exit with
status 2 (:func:`armtrack.cli_support.user_errors`). Progress and pretty output live here only.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from armtrack.cli_support import ThreadsOption, apply_threads, status, stderr, stdout, user_errors
from armtrack.fileio import write_json

if TYPE_CHECKING:  # heavy imports happen inside the commands
    from armtrack.limits.field_fit import FitProgress
    from armtrack.limits.model import JointLimitModel

__all__ = ["app", "print_eval_table", "print_fit_report", "register"]

app = typer.Typer(
    help="Joint limits: fit a model from ROM trials, check poses, evaluate.", no_args_is_help=True
)


def register(root: typer.Typer) -> None:
    """Add the ``limits`` command group to the ``armtrack`` app."""
    root.add_typer(app, name="limits")


# ----------------------------------------------------------------------------------- pretty output


def _fmt(v: object, digits: int = 3) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.{digits}f}"
    return "" if v is None else str(v)


def print_fit_report(model: JointLimitModel, out: Path | None = None) -> None:
    """The short fit report: frames used / dropped by reason, primitives, seconds."""
    from rich.table import Table

    rep = model.fit_report
    fr = rep.get("frames", {})
    t = Table(
        title=f"fit ({'' if model.joint == 'shoulder' else model.joint + ', '}{model.method}, "
        f"{model.side} side, {model.reference} reference)",
        show_header=False,
    )
    t.add_column("what", style="bold")
    t.add_column("value", justify="right")
    if fr:
        t.add_row("frames in", str(fr.get("frames")))
        t.add_row("frames used", str(fr.get("used")))
        for reason, k in (fr.get("dropped_by_reason") or {}).items():
            t.add_row(f"  dropped: {reason}", str(k))
    t.add_row("primitives", str(model.blobs.n_primitives))
    t.add_row("seconds", _fmt(float(rep.get("fit_seconds", math.nan)), 1))
    if out is not None:
        t.add_row("model", str(out))
    stdout().print(t)


def print_eval_table(rows: Sequence[dict[str, object]], title: str = "limits eval") -> None:
    """On a terminal a rich table (metrics as rows, models as columns, narrow enough for it);
    otherwise (piped, captured) the plain Markdown table of :func:`armtrack.limits.evaluate.format_table`."""
    from rich.table import Table

    from armtrack.limits.evaluate import METRICS, format_table

    con = stdout()
    if not con.is_terminal:
        con.print(f"{title}\n{format_table(rows)}", markup=False)
        return

    t = Table(title=title)
    t.add_column("metric", style="bold", no_wrap=True)
    for r in rows:
        t.add_column(str(r["model"]), justify="right", overflow="fold")
    for m in METRICS:
        if any(m in r for r in rows):
            t.add_row(m, *(_fmt(r.get(m)) for r in rows))
    con.print(t)


# ----------------------------------------------------------------------------------------- commands

MarkersetOpt = Annotated[
    str | None,
    typer.Option(
        "--markerset",
        help="Marker set: a built-in (isb, cmu, cmu_bvh, pose2sim, pyomeca, aberdeen) or a YAML file mapping "
        "shoulder/elbow/wrist (and IJ, PX, C7, T8) to the file's labels.",
    ),
]
UnitsOpt = Annotated[
    str | None,
    typer.Option(
        "--units",
        help="The file's length unit where it does not say: mm or m (CSV), m, cm, in or cmu (BVH).",
    ),
]
SideOpt = Annotated[str, typer.Option("--side", help="Which arm: right or left.")]
JointOpt = Annotated[
    str | None,
    typer.Option(
        "--joint",
        help="The joint: shoulder (default) or hip. Any other name is taken as the BVH shoulder "
        "joint (e.g. RightShoulder), as --bvh-joint.",
    ),
]
BvhJointOpt = Annotated[
    str | None,
    typer.Option(
        "--bvh-joint",
        help="BVH only: the joint at the top of the chain, e.g. RightShoulder or RightHip "
        "(default: found by name for the side).",
    ),
]


@app.command("fit")
def fit_cmd(
    inputs: Annotated[
        list[Path], typer.Argument(help="Marker files (.csv, .c3d, .trc, .bvh); frames are pooled.")
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Model file to write (JSON).")] = Path(
        "shoulder_model.json"
    ),
    config: Annotated[
        Path | None, typer.Option("--config", help="LimitsConfig YAML (unknown keys are an error).")
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set", help="Override a config field, KEY=VALUE (repeatable), e.g. guided.steps=100."
        ),
    ] = None,
    markerset: MarkersetOpt = None,
    units: UnitsOpt = None,
    side: SideOpt = "right",
    method: Annotated[
        str | None, typer.Option("--method", help="paper or guided (overrides the config).")
    ] = None,
    joint: JointOpt = None,
    bvh_joint: BvhJointOpt = None,
    threads: ThreadsOption = None,
    lowpass_hz: Annotated[
        float | None,
        typer.Option(
            "--lowpass-hz",
            help="Zero-phase Butterworth low-pass cut-off in Hz (default off; 6 is usual for arms).",
        ),
    ] = None,
    lowpass_order: Annotated[
        int, typer.Option("--lowpass-order", help="Butterworth order (run forward and back).")
    ] = 2,
    fill_gaps: Annotated[
        int,
        typer.Option("--fill-gaps", help="Interpolate marker gaps of at most N frames (0: off)."),
    ] = 0,
    fill_method: Annotated[
        str, typer.Option("--fill-method", help="Gap interpolation: cubic or linear.")
    ] = "cubic",
    gh_centre: Annotated[
        str | None,
        typer.Option(
            "--gh-centre",
            help="score: replace the shoulder marker by the SCoRE functional glenohumeral centre "
            "(needs IJ, PX, C7, T8 and --gh-markers).",
        ),
    ] = None,
    gh_markers: Annotated[
        str | None,
        typer.Option(
            "--gh-markers", help="Comma-separated file labels of >= 3 upper-arm markers (SCoRE)."
        ),
    ] = None,
    max_speed: Annotated[
        float,
        typer.Option("--max-speed", help="Dropout check: fastest plausible marker speed, mm/s."),
    ] = 10_000.0,
    segment_tolerance: Annotated[
        float,
        typer.Option(
            "--segment-tolerance",
            help="Dropout check: allowed relative change of upper-arm and forearm lengths.",
        ),
    ] = 0.2,
) -> None:
    """Fit a joint-limit model on range-of-motion trials."""
    from armtrack.limits import workflows as wf
    from armtrack.limits.io.preprocess import Preprocessing

    with user_errors():
        cfg = wf.limits_config(config, set_ or [], method)
        pre = Preprocessing(
            max_speed_mm_s=max_speed,
            segment_tolerance=segment_tolerance,
            fill_gaps=fill_gaps,
            fill_method=fill_method,  # type: ignore[arg-type]
            lowpass_hz=lowpass_hz,
            lowpass_order=lowpass_order,
            gh_centre=gh_centre,  # type: ignore[arg-type]
            gh_markers=tuple(m.strip() for m in (gh_markers or "").split(",") if m.strip()),
        )
        pre.check()
        wf.require_output_file(out, "model file", "shoulder_model.json")
        for p in inputs:
            wf.require_input_file(p, "input file")
        apply_threads(threads, opencv=False)
        with _FitProgressDisplay(f"fitting {len(inputs)} file(s) ({cfg.method})") as show:
            model = wf.fit_files(
                inputs,
                config=cfg,
                markerset=markerset,
                units=units,
                side=side,
                joint=joint,
                bvh_joint=bvh_joint,
                progress=show,
                preprocessing=pre,
            )
        model.save(out)
    print_fit_report(model, out)


class _FitProgressDisplay:
    """Shows a fit's rounds on stderr: a live spinner line on a terminal, else one line a round."""

    def __init__(self, title: str) -> None:
        self.title = title
        self.console = stderr()
        self._status = None

    def __enter__(self) -> _FitProgressDisplay:
        if self.console.is_terminal:
            self._status = self.console.status(f"{self.title}…")
            self._status.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._status is not None:
            self._status.__exit__(*exc)

    def __call__(self, p: FitProgress) -> None:
        line = (
            f"{self.title}: round {p.round}/{p.max_rounds}, {p.n_primitives} primitives, "
            f"loss {p.loss:.4g}"
        )
        if self._status is not None:
            self._status.update(line + "…")
        else:
            self.console.print(line, markup=False)


@app.command("check")
def check_cmd(
    model_path: Annotated[Path, typer.Argument(metavar="MODEL.json", help="A fitted model file.")],
    poses: Annotated[
        Path,
        typer.Argument(
            metavar="POSES", help="A quaternion table (frame,w,x,y,z) or any marker file."
        ),
    ],
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Result CSV (default: <POSES stem>_check.csv here)."),
    ] = None,
    markerset: MarkersetOpt = None,
    units: UnitsOpt = None,
    side: SideOpt = "right",
    joint: JointOpt = None,
    bvh_joint: BvhJointOpt = None,
) -> None:
    """Check poses against a model: frame,valid,field,distance_deg,reason per frame."""
    from armtrack.limits import workflows as wf
    from armtrack.limits.io import write_rows_csv
    from armtrack.limits.model import JointLimitModel

    with user_errors():
        default_name = f"{poses.stem}_check.csv"
        target = wf.require_output_file(out or Path(default_name), "result CSV", default_name)
        model = JointLimitModel.load(model_path)
        with status("checking…"):
            rows = wf.check_file(
                model,
                poses,
                markerset=markerset,
                units=units,
                side=side,
                joint=joint,
                bvh_joint=bvh_joint,
            )
        write_rows_csv(target, wf.CHECK_HEADER, rows)
    summary = wf.check_summary(rows)
    con = stdout()
    con.print(
        f"{summary['frames']} frames: [green]{summary['valid']} valid[/], "
        f"[red]{summary['invalid']} outside the limits[/], "
        f"{summary['not_evaluated']} not evaluated → {target}"
    )
    for reason, k in summary["reasons"].items():
        con.print(f"  not evaluated: {k} × {reason}", markup=False)


@app.command("synth")
def synth_cmd(
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Folder to write the subject into.")
    ] = Path("results/subject"),
    subject: Annotated[
        Path | None,
        typer.Option("--subject", help="SubjectROM YAML (degrees); default: the built-in subject."),
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seeds the trials and the test poses.")] = 0,
    frames: Annotated[int, typer.Option("--frames", help="Trial frames.")] = 24000,
    noise_mm: Annotated[
        float, typer.Option("--noise-mm", help="Marker noise (Gaussian, mm per coordinate).")
    ] = 1.5,
    test_poses: Annotated[
        int,
        typer.Option(
            "--test-poses",
            help="Uniform test poses (the band, inverted and valid sets get 1/10, 1/20, 1/10 of it).",
        ),
    ] = 200_000,
    threads: ThreadsOption = None,
) -> None:
    """Write a synthetic subject with a known range of motion (trials + labelled test poses)."""
    from armtrack.limits import workflows as wf

    with user_errors():
        rom = wf.subject_rom(subject)
        apply_threads(threads, opencv=False)
        t0 = time.perf_counter()
        with status(f"writing synthetic subject {rom.name!r} ({frames} frames)…"):
            d = wf.synth_subject(
                out, rom, seed=seed, frames=frames, noise_mm=noise_mm, test_poses=test_poses
            )
    _print_written(
        d,
        f"synthetic subject {rom.name!r}, seed {seed}, {frames} frames, noise {noise_mm} mm",
        time.perf_counter() - t0,
    )


def _print_written(d: Path, title: str, seconds: float) -> None:
    from rich.table import Table

    t = Table(title=f"{title} → {d} ({seconds:.1f} s)")
    t.add_column("file", style="bold")
    t.add_column("bytes", justify="right")
    for p in sorted(d.iterdir()):
        if p.is_file() and not p.name.startswith("."):
            t.add_row(p.name, f"{p.stat().st_size:,}")
    stdout().print(t)


@app.command("eval")
def eval_cmd(
    model_path: Annotated[Path, typer.Argument(metavar="MODEL.json", help="A fitted model file.")],
    truth: Annotated[
        Path, typer.Option("--truth", help="A synthetic subject folder (armtrack limits synth).")
    ] = Path("results/subject"),
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Also write the rows as JSON here.")
    ] = None,
    data: Annotated[
        Path | None,
        typer.Option(
            "--data",
            help="A real session (marker file) instead of a truth; more sessions may follow it. "
            "Cross-validates by time blocks.",
        ),
    ] = None,
    more_sessions: Annotated[
        list[Path] | None,
        typer.Argument(
            metavar="[SESSION]...", help="More session files after --data.", show_default=False
        ),
    ] = None,
    markerset: MarkersetOpt = None,
    units: UnitsOpt = None,
    folds: Annotated[int, typer.Option("--folds", help="Time blocks (--data).")] = 5,
    figure: Annotated[
        Path | None, typer.Option("--figure", help="Picture of the frames on the model (PNG).")
    ] = None,
) -> None:
    """Score a model and three baselines against a synthetic subject's truth, or (--data) judge
    it on real sessions without a truth."""
    from armtrack.limits import workflows as wf
    from armtrack.limits.model import JointLimitModel

    if data is not None or more_sessions:
        _eval_data(model_path, data, more_sessions or [], json_out, markerset, units, folds, figure)
        return
    with user_errors():
        if json_out is not None:
            wf.require_output_file(json_out, "JSON file", "limits_eval.json")
        model = JointLimitModel.load(model_path)
        with status("evaluating the model and 3 baselines…"):
            result = wf.evaluate_model(model, truth)
        result["model"]["path"] = str(model_path)
        if json_out is not None:
            write_json(json_out, result)
    print_eval_table(result["rows"], title=f"{model_path.name} vs baselines on {truth}")
    if json_out is not None:
        stdout().print(f"wrote {json_out}", markup=False)


def _eval_data(
    model_path: Path,
    data: Path | None,
    more: list[Path],
    json_out: Path | None,
    markerset: str | None,
    units: str | None,
    folds: int,
    figure: Path | None,
) -> None:
    """``limits eval MODEL --data SESSION [SESSION ...]``: the truth-free evaluation."""
    from armtrack.limits import workflows as wf
    from armtrack.limits.model import JointLimitModel
    from armtrack.limits.realdata import evaluate_sessions, format_realdata

    with user_errors():
        if data is None:
            raise wf.InputError(
                "session files given without --data; pass --data SESSION [SESSION ...]"
            )
        if json_out is not None:
            wf.require_output_file(json_out, "JSON file", "limits_eval.json")
        if figure is not None:
            wf.require_output_file(figure, "figure", "limits_eval.png")
        sessions = [data, *more]
        for p in sessions:
            wf.require_input_file(p, "session file")
        model = JointLimitModel.load(model_path)
        with status(f"cross-validating on {len(sessions)} session(s), {folds} time blocks…"):
            result = evaluate_sessions(
                model, sessions, markerset=markerset, units=units, folds=folds, figure=figure
            )
        result["model"]["path"] = str(model_path)
        if json_out is not None:
            write_json(json_out, result)
    stdout().print(
        format_realdata(result, title=f"{model_path.name} on real sessions"), markup=False
    )
    if json_out is not None:
        stdout().print(f"wrote {json_out}", markup=False)
