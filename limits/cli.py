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

Expected user mistakes (missing or unreadable files, unknown labels, bad config, corrupt model,
values out of range) print one red ``error: …`` line on stderr and exit with status 2; anything
else is a bug and keeps its traceback. Progress and pretty output live here only; the functions
:func:`fit_files`, :func:`check_file` and :func:`evaluate_model` hold the work, return plain data,
and are reused by ``armtrack demo``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import typer

from armtrack.fileio import write_json

if TYPE_CHECKING:  # heavy imports happen inside the commands
    from armtrack.limits.model import JointLimitModel, LimitsConfig

__all__ = [
    "CHECK_HEADER",
    "app",
    "check_file",
    "evaluate_model",
    "fit_files",
    "register",
    "user_errors",
]

log = logging.getLogger(__name__)

#: Columns of ``armtrack limits check``'s result table.
CHECK_HEADER = ("frame", "valid", "field", "distance_deg", "reason")

#: Fewest usable frames a model is fitted on (``JointLimitModel.fit`` refuses fewer).
MIN_FRAMES = 50

#: Model names of :func:`evaluate_model`'s rows, in table order.
MODEL_ROW = "model"
BASELINE_ROWS = ("euler_box", "swing_twist_cone", "nearest_neighbour")

app = typer.Typer(
    help="Joint limits: fit a model from ROM trials, check poses, evaluate.", no_args_is_help=True
)


def register(root: typer.Typer) -> None:
    """Add the ``limits`` command group to the ``armtrack`` app."""
    root.add_typer(app, name="limits")


# ------------------------------------------------------------------------------ errors and output


class UserError(ValueError):
    """A mistake of the user's the CLI reports in one line (no traceback)."""


def _stderr():
    from rich.console import Console

    return Console(stderr=True, soft_wrap=True, highlight=False)


def _stdout():
    from rich.console import Console

    return Console(soft_wrap=True, highlight=False)


def fail(message: str) -> NoReturn:
    """Print ``error: message`` (one red line on stderr) and exit with status 2."""
    from rich.text import Text

    line = " ".join(str(message).split())  # one line, whatever the message holds
    _stderr().print(Text(f"error: {line}", style="bold red"))
    raise typer.Exit(2)


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Turn the expected user mistakes into :func:`fail`; other exceptions keep their traceback.

    Expected: :class:`armtrack.config.ConfigError`, :class:`armtrack.limits.ModelFileError`,
    :class:`armtrack.limits.io.MarkerFileError` and every other ``ValueError`` raised by the library's
    input checks, missing files (``FileNotFoundError``) and files that cannot be written or read
    for permission reasons.
    """
    try:
        yield
    except (
        ValueError,
        FileNotFoundError,
        IsADirectoryError,
        NotADirectoryError,
        PermissionError,
    ) as err:
        fail(str(err) or type(err).__name__)


@contextlib.contextmanager
def _status(message: str) -> Iterator[None]:
    """A rich spinner on stderr while a step runs (invisible when stderr is not a terminal)."""
    with _stderr().status(message):
        yield


def _existing_file(path: Path, what: str) -> Path:
    if not path.exists():
        raise UserError(f"{path}: {what} not found; check the path")
    if path.is_dir():
        raise UserError(f"{path}: is a folder, expected a {what}")
    return path


# --------------------------------------------------------------------------------- the work itself


def _resolve_config(
    config: Path | None, overrides: Sequence[str], method: str | None
) -> LimitsConfig:
    from armtrack.limits.model import LimitsConfig

    from armtrack.config import load_config

    sets = list(overrides or [])
    if method is not None:
        sets.append(f"method={method}")
    return load_config(LimitsConfig, config, sets)


def fit_files(
    inputs: Sequence[str | Path],
    *,
    config: LimitsConfig | None = None,
    markerset: str | None = None,
    units: str | None = None,
    side: str = "right",
    joint: str | None = None,
) -> JointLimitModel:
    """Read marker files, compute shoulder frames of each, and fit one model on all of them.

    Args:
        inputs: marker files (``.csv``, ``.c3d``, ``.trc``, ``.bvh``); their frames are pooled.
        config: the fit's settings (default :class:`armtrack.limits.LimitsConfig`).
        markerset, units, joint, side: how to read the files (see :func:`armtrack.limits.io.read_markers`).

    Returns:
        The fitted model; ``fit_report["frames"]`` has frames in / used / dropped by reason (all
        inputs together) and ``fit_report["inputs"]`` the same per input; the provenance records
        each input's path and SHA-256 and the reading options.

    Raises:
        ValueError: unreadable input, no or too few usable frames, inputs in different reference
            frames (every message names the file and the fix).
    """
    import torch
    from armtrack.limits.frames import frames_from_markers
    from armtrack.limits.io import read_markers
    from armtrack.limits.model import JointLimitModel, LimitsConfig

    from armtrack.fileio import sha256_file

    cfg = config if config is not None else LimitsConfig()
    if not inputs:
        raise UserError("no input files; pass one or more marker files (.csv, .c3d, .trc, .bvh)")
    if side not in ("right", "left"):
        raise UserError(f"--side: expected 'right' or 'left', got {side!r}")
    quats, per_input, refs = [], [], {}
    total: dict[str, Any] = {"frames": 0, "used": 0, "dropped": 0, "dropped_by_reason": {}}
    for raw_path in inputs:
        path = Path(raw_path)
        data = read_markers(path, markerset=markerset, units=units, joint=joint, side=side)  # type: ignore[arg-type]
        frames = frames_from_markers(
            data.markers,
            side=side,  # type: ignore[arg-type]
            reference=cfg.reference,
            min_elbow_flexion_deg=cfg.min_elbow_flexion_deg,
        )
        rep = frames.report()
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
            }
        )
        total["frames"] += rep["frames"]
        total["used"] += rep["used"]
        total["dropped"] += rep["dropped"]
        for k, v in rep["dropped_by_reason"].items():  # type: ignore[union-attr]
            total["dropped_by_reason"][k] = total["dropped_by_reason"].get(k, 0) + v
    if len(set(refs.values())) > 1:
        which = ", ".join(f"{Path(p).name}: {r}" for p, r in refs.items())
        raise UserError(
            f"the inputs use different reference frames ({which}); a model needs one — pass "
            f"--set reference=lab to use the lab axes for all, or fit the files separately"
        )
    reference = next(iter(refs.values()))
    n_used = int(total["used"])
    names = ", ".join(Path(p).name for p in refs)
    if n_used < MIN_FRAMES:
        drops = "; ".join(f"{v} {k}" for k, v in total["dropped_by_reason"].items()) or "none"
        raise UserError(
            f"too few usable frames to fit a model: {n_used} of {total['frames']} in {names} "
            f"(need at least {MIN_FRAMES}; dropped: {drops}); record longer range-of-motion "
            f"trials or add more input files"
        )
    total["reference"], total["side"] = reference, side
    q = torch.cat(quats)
    return JointLimitModel.fit(
        q,
        cfg,
        side=side,
        reference=reference,
        provenance={
            "command": "armtrack limits fit",
            "inputs": [{"path": p["path"], "sha256": p["sha256"]} for p in per_input],
            "read_options": {"markerset": markerset, "units": units, "joint": joint, "side": side},
        },
        extra_report={"frames": total, "inputs": per_input},
    )


def _model_min_flexion(model: JointLimitModel) -> float:
    cfg = model.provenance.get("config", {})
    try:
        return float(cfg.get("min_elbow_flexion_deg", 20.0))
    except (TypeError, ValueError, AttributeError):
        return 20.0


def check_file(
    model: JointLimitModel,
    poses_path: str | Path,
    *,
    markerset: str | None = None,
    units: str | None = None,
    side: str = "right",
    joint: str | None = None,
) -> list[tuple[object, ...]]:
    """Rows ``(frame, valid, field, distance_deg, reason)`` for every frame of a poses file.

    ``valid`` is 1 or 0; frames that cannot be evaluated get ``None`` in ``valid``, ``field`` and
    ``distance_deg`` and a ``reason``. A quaternion table (``frame,w,x,y,z``) is taken as the
    shoulder rotation in the model's reference frame; a marker file goes through
    :func:`armtrack.limits.frames_from_markers` with the model's reference and elbow-flexion threshold.

    Raises:
        ValueError: the model is for another side, the poses file is unreadable, or its markers
            cannot give the model's reference frame.
    """
    import torch
    from armtrack.limits.frames import frames_from_markers
    from armtrack.limits.io import read_poses

    if side != model.side:
        raise UserError(
            f"the model is for the {model.side} side but --side is {side}; pass --side {model.side} "
            f"to check {model.side}-arm poses, or fit a {side} model (armtrack limits fit --side {side})"
        )
    poses = read_poses(poses_path, markerset=markerset, units=units, joint=joint, side=side)  # type: ignore[arg-type]
    frame_numbers = [int(f) for f in poses.frame_numbers]
    n = len(frame_numbers)
    reasons = [""] * n
    q = torch.full((n, 4), math.nan, dtype=torch.float64)
    if poses.kind == "quaternions":
        reasons = list(poses.reasons)
        q = torch.as_tensor(poses.quaternions, dtype=torch.float64)
    else:
        assert poses.markers is not None
        try:
            frames = frames_from_markers(
                poses.markers.markers,
                side=side,  # type: ignore[arg-type]
                reference=model.reference,  # type: ignore[arg-type]
                min_elbow_flexion_deg=_model_min_flexion(model),
            )
        except ValueError as err:
            hint = (
                "the model was fitted in the ISB thorax frame: map IJ, PX, C7, T8 in the "
                "--markerset, or check with a model fitted on lab-frame data"
                if model.reference == "isb"
                else f"the model was fitted in the {model.reference} reference frame"
            )
            raise UserError(f"{poses_path}: {err} ({hint})") from None
        reasons = list(frames.reasons)
        q[frames.frame_index] = frames.quaternions
    ok = torch.tensor([r == "" for r in reasons], dtype=torch.bool)
    valid = field = dist = None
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
            assert valid is not None and field is not None and dist is not None
            rows.append((frame_numbers[i], int(bool(valid[j])), field[j], dist[j], ""))
            j += 1
    return rows


def _trial_quaternions(model: JointLimitModel, subject_dir: Path) -> tuple[Any, dict[str, Any]]:
    from armtrack.limits.frames import frames_from_markers
    from armtrack.limits.io import read_markers

    data = read_markers(subject_dir / "trials.csv")
    frames = frames_from_markers(
        data.markers,
        side=model.side,  # type: ignore[arg-type]
        reference=model.reference,  # type: ignore[arg-type]
        min_elbow_flexion_deg=_model_min_flexion(model),
    )
    return frames.quaternions, frames.report()


def evaluate_model(
    model: JointLimitModel, truth_dir: str | Path, *, n_uniform_clamp: int = 2000
) -> dict[str, Any]:
    """The model and three baselines fitted on the truth folder's trials, scored against the truth.

    The baselines (:class:`armtrack.limits.baselines.EulerBox`, :class:`armtrack.limits.baselines.SwingTwistCone`,
    :class:`armtrack.limits.baselines.NearestNeighbourField`) are fitted on ``trials.csv`` through the same
    pipeline as ``armtrack limits fit`` (:func:`armtrack.limits.io.read_markers` →
    :func:`armtrack.limits.frames_from_markers` with the model's side, reference and elbow threshold).

    Returns:
        ``{"rows": [...], "trial_frames": {...}, "baselines": {...}, "truth": str}``; rows as
        :func:`armtrack.limits.evaluate.evaluate` gives them, the model's first (named ``"model"``).

    Raises:
        ValueError / FileNotFoundError: the folder is not a synthetic subject, or the model is
            for the left side (the synthetic subject is a right shoulder).
    """
    from armtrack.limits.baselines import EulerBox, NearestNeighbourField, SwingTwistCone
    from armtrack.limits.evaluate import evaluate
    from armtrack.limits.synth import load_synthetic_subject

    d = Path(truth_dir)
    if not d.is_dir():
        raise UserError(
            f"{d}: truth folder not found; write one with `armtrack limits synth -o {d}`"
        )
    files = load_synthetic_subject(d)
    if model.side != "right":
        raise UserError(
            f"the model is for the {model.side} side, but a synthetic subject is a right shoulder; "
            f"evaluate a right model"
        )
    q, report = _trial_quaternions(model, d)
    if len(q) < MIN_FRAMES:
        raise UserError(f"{d / 'trials.csv'}: only {len(q)} usable frames to fit the baselines")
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
        title=f"fit ({model.method}, {model.side} side, {model.reference} reference)",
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
    _stdout().print(t)


def print_eval_table(rows: Sequence[dict[str, object]], title: str = "limits eval") -> None:
    """On a terminal a rich table (metrics as rows, models as columns, narrow enough for it);
    otherwise (piped, captured) the plain Markdown table of :func:`armtrack.limits.evaluate.format_table`."""
    from armtrack.limits.evaluate import METRICS, format_table
    from rich.table import Table

    con = _stdout()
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
        help="Marker set: a built-in (isb, cmu, pose2sim, pyomeca) or a YAML file mapping "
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
    str | None, typer.Option("--joint", help="BVH only: the shoulder joint, e.g. RightShoulder.")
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
) -> None:
    """Fit a joint-limit model on range-of-motion trials."""
    with user_errors():
        if method is not None and method not in ("paper", "guided"):
            raise UserError(f"--method: expected 'paper' or 'guided', got {method!r}")
        cfg = _resolve_config(config, set_ or [], method)
        for p in inputs:
            _existing_file(p, "input file")
        with _status(f"fitting {len(inputs)} file(s) ({cfg.method})…"):
            model = fit_files(
                inputs, config=cfg, markerset=markerset, units=units, side=side, joint=joint
            )
        model.save(out)
    print_fit_report(model, out)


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
) -> None:
    """Check poses against a model: frame,valid,field,distance_deg,reason per frame."""
    from armtrack.limits.io import write_rows_csv
    from armtrack.limits.model import JointLimitModel

    with user_errors():
        model = JointLimitModel.load(model_path)
        _existing_file(poses, "poses file")
        target = out if out is not None else Path(f"{poses.stem}_check.csv")
        with _status("checking…"):
            rows = check_file(
                model, poses, markerset=markerset, units=units, side=side, joint=joint
            )
        write_rows_csv(target, CHECK_HEADER, rows)
    n = len(rows)
    n_valid = sum(1 for r in rows if r[1] == 1)
    n_invalid = sum(1 for r in rows if r[1] == 0)
    skipped: dict[str, int] = {}
    for r in rows:
        if r[4]:
            skipped[str(r[4])] = skipped.get(str(r[4]), 0) + 1
    con = _stdout()
    con.print(
        f"{n} frames: [green]{n_valid} valid[/], [red]{n_invalid} outside the limits[/], "
        f"{n - n_valid - n_invalid} not evaluated → {target}"
    )
    for reason, k in skipped.items():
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
) -> None:
    """Write a synthetic subject with a known range of motion (trials + labelled test poses)."""
    with user_errors():
        if frames < 1:
            raise UserError(f"--frames: expected a positive number, got {frames}")
        if noise_mm < 0 or not math.isfinite(noise_mm):
            raise UserError(f"--noise-mm: expected a non-negative number, got {noise_mm}")
        if test_poses < 20:
            raise UserError(f"--test-poses: expected at least 20, got {test_poses}")
        from armtrack.limits.synth import SubjectROM, write_synthetic_subject

        from armtrack.config import load_config

        rom = load_config(SubjectROM, subject) if subject is not None else SubjectROM()
        t0 = time.perf_counter()
        with _status(f"writing synthetic subject {rom.name!r} ({frames} frames)…"):
            d = write_synthetic_subject(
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
    _stdout().print(t)


@app.command("eval")
def eval_cmd(
    model_path: Annotated[Path, typer.Argument(metavar="MODEL.json", help="A fitted model file.")],
    truth: Annotated[
        Path, typer.Option("--truth", help="A synthetic subject folder (armtrack limits synth).")
    ] = Path("results/subject"),
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Also write the rows as JSON here.")
    ] = None,
) -> None:
    """Score a model and three baselines against a synthetic subject's truth."""
    from armtrack.limits.model import JointLimitModel

    with user_errors():
        model = JointLimitModel.load(model_path)
        with _status("evaluating the model and 3 baselines…"):
            result = evaluate_model(model, truth)
        result["model"]["path"] = str(model_path)
        if json_out is not None:
            write_json(json_out, result)
    print_eval_table(result["rows"], title=f"{model_path.name} vs baselines on {truth}")
    if json_out is not None:
        _stdout().print(f"wrote {json_out}", markup=False)
