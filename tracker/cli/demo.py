"""``armtrack demo``: the whole chain on synthetic data, with pictures: limits, then tracking.

:func:`armtrack.tracker.stages.run_limits_demo` writes a synthetic subject (default subject, seed 0), fits a joint-limit
model with the default config, scores it beside three baselines and draws the fitted valid set
against the truth. Its outputs, in ``DIR`` (default ``results/demo``)::

    subject/              the synthetic subject (armtrack limits synth)
    shoulder_model.json   the fitted model (armtrack limits fit)
    limits_config.yaml    the resolved fit config
    limits_eval.json      the eval rows (armtrack limits eval --json)
    limits_eval.md        the same rows as a Markdown table
    limits_field.png      slices of the fitted valid set vs the truth, in swing/twist angles

Then :func:`armtrack.tracker.stages.run_track_demo` tracks the bundled inverted-arm scene with and without the fitted
model (the same fit, ``fit.prior`` both / none)::

    metrics.json          {"with_limits": …, "without_limits": …} for sample_scenes/inverted_arm
                          (inverted fraction, twist / elbow / wrist errors, fit rate)
    track_config.yaml     the resolved tracking config (each run folder has its own too)
    track/                with_limits/, without_limits/ (poses.json, metrics.json, figures,
                          clouds/), comparison.png (both fits side by side, the seed paper's
                          Figure 4), errors.png (both runs' errors against frame)

Then :func:`armtrack.tracker.stages.run_upper_demo` renders the upper-body inverted arm
(``sample_scenes/upper_inverted_arm``: the right arm twists while straight with the forearm
turning back, so the images never show the twist) and tracks thorax and both arms from its
images alone, sizes calibrated, with and without the model::

    scenes/upper_inverted_arm/   the rendered scene (kept; a re-run renders nothing)
    upper_track/          with_limits/, without_limits/ (poses.json, sizes.json, metrics.json),
                          clouds/ (body clouds, shared), comparison.png (both fits over the
                          images), metrics.json (both runs)
    inverted_arm.mp4      both fits drawn over a camera's images, side by side
    inverted_arm.rrd      a rerun recording: cameras, images, clouds, both fits, the truth

``--quick`` uses a small subject and a short fit, and tracks 8 frames of the bundled scene only
and renders and tracks 3 upper-body frames (seconds, for tests); its numbers say little.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from armtrack.cli_support import ThreadsOption

__all__ = ["demo", "register"]

DEFAULT_OUT = Path("results/demo")

#: Metrics of the summary table the command prints (the full table is in ``limits_eval.md``).
SUMMARY_METRICS = {
    "iou": "iou",
    "band_accuracy": "band",
    "inverted_rejection": "inv.",
    "valid_recall": "recall",
    "clamp_success_when_rejected": "clamp ok",
    "clamp_excess_when_rejected": "excess",
}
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


def demo(
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Output folder (default: results/demo).")
    ] = DEFAULT_OUT,
    quick: Annotated[
        bool, typer.Option("--quick", help="A small subject and a short fit (seconds; for tests).")
    ] = False,
    seed: Annotated[int, typer.Option("--seed", help="Seeds the synthetic subject.")] = 0,
    threads: ThreadsOption = None,
) -> None:
    """Run the demo chain: subject → joint-limit model → eval → tracking with and without limits."""
    from rich.table import Table

    from armtrack.cli_support import apply_threads, status, stdout, user_errors

    with user_errors():
        from armtrack.tracker.stages import run_limits_demo, run_track_demo, run_upper_demo

        apply_threads(threads, opencv=True)
        res = run_limits_demo(out, quick=quick, seed=seed, status=status)
        track = run_track_demo(out, res["model_path"], quick=quick, status=status)
        upper = run_upper_demo(out, res["model_path"], quick=quick, status=status)
    con = stdout()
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
    from armtrack.tracker.cli.track import upper_summary_cells

    ut = Table(
        title="upper body from images alone (inverted arm, forearm hiding the twist): with vs "
        "without joint limits",
        caption="half-turn: right or left arm twist error > 90° on frames with true flexion ≥ "
        "30°; backwards elbow: fitted flexion < −10°; MPJPE over shoulders, elbows, wrists; "
        "sizes: largest body-measure error (all metrics: upper_track/metrics.json)",
    )
    ut.add_column("metric", no_wrap=True)
    runs = [k for k in ("with_limits", "without_limits") if upper["metrics"].get(k) is not None]
    for key in runs:
        ut.add_column(_RUN_LABELS[key], justify="right", no_wrap=True)
    columns = []
    for key in runs:
        cells = upper_summary_cells(upper["metrics"][key])
        run = upper["run"][key]
        shared = upper["run"].get("clouds_timings_s", {})
        n = max(len(run.poses), 1)
        e2e = n / max(run.timings_s["track_s"] + sum(shared.values()), 1e-9)
        cells["fit frames/s"] = f"{run.timings_s['fit_fps']:.2f}"
        cells["end-to-end frame-sets/s"] = f"{e2e:.2f}"
        columns.append(cells)
    for name in columns[0] if columns else ():
        ut.add_row(name, *(c[name] for c in columns))
    con.print(ut)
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
            "render": str(Path(out) / "scenes" / "upper_inverted_arm"),
            "upper_track": str(Path(out) / "upper_track"),
            "viewers": ", ".join(str(p) for p in upper.get("viewers", ())),
        }
    )
    for step, s in {**res["seconds"], **track["seconds"], **upper["seconds"]}.items():
        t.add_row(step, f"{s:.1f}", str(outputs.get(step, "")))
    con.print(t)


def register(app: typer.Typer) -> None:
    """Add ``armtrack demo`` to the app."""
    app.command("demo")(demo)
