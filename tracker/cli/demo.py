"""``armtrack demo``: the whole chain on synthetic data, with pictures: limits, then tracking.

:func:`run_limits_demo` writes a synthetic subject (default subject, seed 0), fits a joint-limit
model with the default config, scores it beside three baselines and draws the fitted valid set
against the truth. Its outputs, in ``DIR`` (default ``results/demo``)::

    subject/              the synthetic subject (armtrack limits synth)
    shoulder_model.json   the fitted model (armtrack limits fit)
    limits_config.yaml    the resolved fit config
    limits_eval.json      the eval rows (armtrack limits eval --json)
    limits_eval.md        the same rows as a Markdown table
    limits_field.png      slices of the fitted valid set vs the truth, in swing/twist angles

Then :func:`run_track_demo` tracks the bundled inverted-arm scene with and without the fitted
model (the same fit, ``fit.prior`` both / none)::

    metrics.json          {"with_limits": …, "without_limits": …} for sample_scenes/inverted_arm
                          (inverted fraction, twist / elbow / wrist errors, fit rate)
    track_config.yaml     the resolved tracking config (each run folder has its own too)
    track/                with_limits/, without_limits/ (poses.json, metrics.json, figures,
                          clouds/), comparison.png (both fits side by side, the seed paper's
                          Figure 4), errors.png (both runs' errors against frame)

``--quick`` uses a small subject and a short fit, and tracks 8 frames of the bundled scene only
(seconds, for tests); its numbers say little.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = [
    "QUICK_FIT",
    "demo",
    "plot_limits_field",
    "register",
    "run_limits_demo",
    "run_track_demo",
]

log = logging.getLogger(__name__)

DEFAULT_OUT = Path("results/demo")

#: ``--quick``: subject sizes and fit overrides (seconds instead of a minute).
QUICK_SUBJECT = {
    "n_frames": 4000,
    "n_uniform": 5000,
    "n_band": 2000,
    "n_inverted": 1000,
    "n_valid": 2000,
}
QUICK_FIT = {"guided": {"steps": 60, "refine_rounds": 0, "grid": 48}}

#: Metrics of the summary table the command prints (the full table is in ``limits_eval.md``).
SUMMARY_METRICS = {
    "iou": "iou",
    "band_accuracy": "band",
    "inverted_rejection": "inv.",
    "valid_recall": "recall",
    "clamp_success_when_rejected": "clamp ok",
    "clamp_excess_when_rejected": "excess",
}

#: Planes of elevation (degrees) drawn in ``limits_field.png``.
PLOT_PLANES_DEG = (0.0, 90.0, 180.0, -90.0)
_PLANE_NAMES = {0.0: "abduction", 90.0: "flexion", 180.0: "cross-body", -90.0: "extension"}


@contextmanager
def _no_status(_: str) -> Iterator[None]:
    yield


def run_limits_demo(
    out_dir: str | Path,
    *,
    quick: bool = False,
    seed: int = 0,
    status: Callable[[str], Any] | None = None,
) -> dict[str, Any]:
    """Synthetic subject → fit → eval → picture, all written under ``out_dir``.

    Args:
        out_dir: the output folder (created).
        quick: a small subject and a short fit (for tests).
        seed: seeds the synthetic subject.
        status: optional ``status(message)`` context-manager factory (e.g. a rich console's
            ``status``) shown around each step.

    Returns:
        ``{"out_dir", "subject_dir", "model_path", "config_path", "eval_json", "eval_md",
        "field_png", "rows", "fit_report", "seconds": {step: s}}`` (paths as :class:`Path`).
    """
    from armtrack.limits.cli import evaluate_model, fit_files
    from armtrack.limits.evaluate import format_table
    from armtrack.limits.model import LimitsConfig
    from armtrack.limits.synth import write_synthetic_subject

    from armtrack.config import load_config, save_config
    from armtrack.fileio import atomic_write, write_json

    st = status or _no_status
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}

    t0 = time.perf_counter()
    subject_dir = out / "subject"
    sizes = QUICK_SUBJECT if quick else {}
    with st("writing the synthetic subject…"):
        write_synthetic_subject(subject_dir, seed=seed, **sizes)
    seconds["synth"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    cfg = load_config(LimitsConfig, QUICK_FIT if quick else None)
    with st(f"fitting the joint-limit model ({cfg.method})…"):
        model = fit_files([subject_dir / "trials.csv"], config=cfg)
    model_path = out / "shoulder_model.json"
    model.save(model_path)
    config_path = out / "limits_config.yaml"
    save_config(cfg, config_path)
    seconds["fit"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    with st("evaluating against the truth and 3 baselines…"):
        result = evaluate_model(model, subject_dir)
    result["model"]["path"] = str(model_path)
    eval_json = out / "limits_eval.json"
    write_json(eval_json, result)
    eval_md = out / "limits_eval.md"
    with atomic_write(eval_md) as f:
        f.write(
            f"# Joint limits: model vs baselines on the synthetic subject (seed {seed}"
            f"{', quick' if quick else ''})\n\n{format_table(result['rows'])}\n"
        )
    seconds["eval"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    field_png = out / "limits_field.png"
    with st("drawing the valid set…"):
        plot_limits_field(model, subject_dir, field_png)
    seconds["plot"] = time.perf_counter() - t0
    return {
        "out_dir": out,
        "subject_dir": subject_dir,
        "model_path": model_path,
        "config_path": config_path,
        "eval_json": eval_json,
        "eval_md": eval_md,
        "field_png": field_png,
        "rows": result["rows"],
        "fit_report": model.fit_report,
        "seconds": seconds,
    }


def plot_limits_field(
    model: Any,
    subject_dir: str | Path,
    path: str | Path,
    *,
    planes_deg: tuple[float, ...] = PLOT_PLANES_DEG,
    plane_window_deg: float = 15.0,
) -> Path:
    """Slices of the model's valid set vs the truth, elevation × twist at a few planes of elevation.

    Each panel is one plane of elevation ``φ``: the model's valid set filled (blue), the truth's
    boundary as a black line, and the trial samples (shoulder frames of ``trials.csv``) whose
    plane is within ``plane_window_deg`` of ``φ`` as dots. Angles as in :mod:`armtrack.limits.synth.subject`.

    Returns:
        ``path`` (a PNG, written atomically).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch
    from armtrack.limits.cli import _trial_quaternions
    from armtrack.limits.synth import (
        compose_swing_twist,
        decompose_swing_twist,
        load_synthetic_subject,
    )

    from armtrack.fileio import atomic_write

    files = load_synthetic_subject(subject_dir)
    q_trials, _ = _trial_quaternions(model, Path(subject_dir))
    s_th, s_ph, s_tw = decompose_swing_twist(q_trials)
    th = torch.linspace(0.0, 180.0, 91, dtype=torch.float64)
    tw = torch.linspace(-180.0, 180.0, 145, dtype=torch.float64)
    g_th, g_tw = torch.meshgrid(th, tw, indexing="ij")
    fig, axes = plt.subplots(1, len(planes_deg), figsize=(4.2 * len(planes_deg), 4.4), sharey=True)
    axes = list(axes) if len(planes_deg) > 1 else [axes]
    for ax, ph in zip(axes, planes_deg, strict=True):
        q = compose_swing_twist(g_th, torch.full_like(g_th, ph), g_tw)
        inside = model.contains(q).to(torch.float64).numpy()
        truth = files.subject.contains(q).to(torch.float64).numpy()
        ext = (tw[0].item(), tw[-1].item(), th[0].item(), th[-1].item())
        ax.imshow(
            inside,
            origin="lower",
            extent=ext,
            aspect="auto",
            cmap="Blues",
            vmin=0.0,
            vmax=1.6,
            interpolation="nearest",
        )
        ax.contour(g_tw.numpy(), g_th.numpy(), truth, levels=[0.5], colors="black", linewidths=1.2)
        d = torch.remainder(s_ph - ph + 180.0, 360.0) - 180.0
        near = d.abs() <= plane_window_deg
        ax.scatter(s_tw[near].numpy(), s_th[near].numpy(), s=2, c="tab:orange", alpha=0.5, lw=0)
        ax.set_title(
            f"plane {ph:+.0f}° ({_PLANE_NAMES.get(ph, '')}), {int(near.sum())} samples", fontsize=9
        )
        ax.set_xlabel("twist τ (°, > 0 external)")
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
    axes[0].set_ylabel("elevation θ (°)")
    fig.suptitle(
        f"fitted valid set (blue, {model.method}, {model.blobs.n_primitives} primitives) vs truth "
        f"(black line); trial samples within ±{plane_window_deg:g}° of the plane (orange)",
        fontsize=10,
    )
    fig.tight_layout()
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
    return Path(path)


#: The tracking part's scene (bundled, pre-rendered).
TRACK_SCENE = Path("sample_scenes/inverted_arm")
TRACK_CONFIG = Path("configs/track/default.yaml")
#: Frames drawn side by side in the comparison figures.
TRACK_FIGURE_FRAMES = (0, 13, 26, 39)
#: Metric keys of the tracking summary table.
TRACK_SUMMARY = {
    "inverted_fraction": "inverted",
    "twist_error_deg_median_flexed": "twist°",
    "elbow_error_mm_median": "elbow",
    "wrist_error_mm_median": "wrist",
    "fit_fps": "fps",
}
_SCENE_LABELS = {"inverted_arm": "bundled"}
_RUN_LABELS = {"with_limits": "limits", "without_limits": "no limits"}


def run_track_demo(
    out_dir: str | Path,
    model_path: str | Path,
    *,
    quick: bool = False,
    status: Callable[[str], Any] | None = None,
) -> dict[str, Any]:
    """Track the inverted-arm scene with and without the joint-limit model; write the comparison.

    The bundled ``sample_scenes/inverted_arm`` is tracked twice (:func:`tracker.track.
    compare_with_without_limits`: the same fit with ``fit.prior`` both / none) into
    ``DIR/track/`` (the bundled scene straightens the elbow fully while the arm twists by 100°).
    Writes ``DIR/metrics.json`` = ``{"with_limits": …, "without_limits": …}`` and
    ``DIR/track_config.yaml`` (the resolved tracking config; each run folder has its own).
    ``quick`` tracks the first 8 frames only.

    Returns:
        ``{"metrics", "runs": {scene: comparison dict}, "figures": [paths], "seconds"}``.
    """
    from armtrack.limits.model import JointLimitModel
    from armtrack.tracker.fitting.sequence import (
        TrackConfig,
        compare_with_without_limits,
    )

    from armtrack.config import load_config, save_config
    from armtrack.fileio import write_json
    from armtrack.resources import default_path

    st = status or _no_status
    out = Path(out_dir)
    model = JointLimitModel.load(model_path, side="right")
    cfg = load_config(TrackConfig, default_path(str(TRACK_CONFIG)))
    save_config(cfg, out / "track_config.yaml")
    seconds: dict[str, float] = {}
    runs: dict[str, dict[str, Any]] = {}
    t0 = time.perf_counter()
    with st("tracking the inverted-arm scene with and without limits…"):
        runs["inverted_arm"] = compare_with_without_limits(
            default_path(str(TRACK_SCENE)),
            out / "track",
            model,
            cfg,
            frames=range(8) if quick else None,
            figure_frames=() if quick else TRACK_FIGURE_FRAMES,
            limits_path=str(model_path),
        )
    seconds["track"] = time.perf_counter() - t0
    metrics: dict[str, Any] = dict(runs["inverted_arm"]["metrics"] or {})
    write_json(out / "metrics.json", metrics)
    figures = [p for r in runs.values() for p in r["figures"]]
    return {"metrics": metrics, "runs": runs, "figures": figures, "seconds": seconds}


def demo(
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Output folder (default: results/demo).")
    ] = DEFAULT_OUT,
    quick: Annotated[
        bool, typer.Option("--quick", help="A small subject and a short fit (seconds; for tests).")
    ] = False,
    seed: Annotated[int, typer.Option("--seed", help="Seeds the synthetic subject.")] = 0,
) -> None:
    """Run the demo chain: subject → joint-limit model → eval → tracking with and without limits."""
    from armtrack.limits.cli import user_errors
    from rich.console import Console
    from rich.table import Table

    err = Console(stderr=True)
    with user_errors():
        res = run_limits_demo(out, quick=quick, seed=seed, status=err.status)
        track = run_track_demo(out, res["model_path"], quick=quick, status=err.status)
    con = Console(highlight=False)
    s = Table(
        title="joint limits vs the truth",
        caption="iou on uniform poses, band: accuracy within 20° of the boundary, inv.: rejection of "
        "inverted poses, recall of valid poses; of the rejected invalid band poses, clamp ok: "
        "the fraction projected into the truth, excess: median angle moved ÷ nearest valid "
        "angle (all metrics: limits_eval.md)",
    )
    s.add_column("model", style="bold", no_wrap=True)
    for label in SUMMARY_METRICS.values():
        s.add_column(label, justify="right", no_wrap=True)
    for r in res["rows"]:
        s.add_row(str(r["model"]), *(f"{float(r[m]):.3f}" for m in SUMMARY_METRICS))
    con.print(s)
    tr = Table(
        title="tracking the inverted arm: with vs without joint limits",
        caption="inverted: twist error > 90° or flexion < 0; medians: twist (°) on frames with "
        "true flexion ≥ 30°, elbow and wrist errors (mm); fps of the fit (all metrics: metrics.json)",
    )
    tr.add_column("scene", style="bold", no_wrap=True)
    tr.add_column("run", no_wrap=True)
    for label in TRACK_SUMMARY.values():
        tr.add_column(label, justify="right", no_wrap=True)
    for scene, run in track["runs"].items():
        for key in ("with_limits", "without_limits"):
            m = (run["metrics"] or {}).get(key)
            if m is None:
                continue
            cells = [
                f"{100 * float(m[k]):.0f}%" if k == "inverted_fraction" else f"{float(m[k]):.1f}"
                for k in TRACK_SUMMARY
            ]
            tr.add_row(_SCENE_LABELS.get(scene, scene), _RUN_LABELS[key], *cells)
    con.print(tr)
    t = Table(title=f"armtrack demo → {res['out_dir']}")
    t.add_column("step", style="bold")
    t.add_column("seconds", justify="right")
    t.add_column("output")
    outputs = {
        "synth": res["subject_dir"],
        "fit": res["model_path"],
        "eval": f"{res['eval_json']}, {res['eval_md']}",
        "plot": res["field_png"],
    }
    outputs.update(
        {
            "track": f"{Path(out) / 'metrics.json'}, {Path(out) / 'track'}",
        }
    )
    for step, s in {**res["seconds"], **track["seconds"]}.items():
        t.add_row(step, f"{s:.1f}", str(outputs.get(step, "")))
    con.print(t)


def register(app: typer.Typer) -> None:
    """Add ``armtrack demo`` to the app."""
    app.command("demo")(demo)
