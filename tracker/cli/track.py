"""``armtrack track``: fit the body to every frame of a scene folder, with or without joint limits.

    armtrack track [SCENE_DIR] --limits MODEL.json | --no-limits [-o OUT] [--config FILE]
                   [--body auto|upper|arm] [--frames A:B] [--clouds DIR]
                   [--prior both|shoulder|elbow|none] [--set K=V] [--threads N]

``--body upper`` (the default for every folder but a rendered single-arm scene) fits the upper
body — thorax and both arms, body sizes calibrated on the first frames — from the images and
the calibration alone (:func:`armtrack.tracker.stages.upper_track.track_upper_scene`): it writes
``OUT/poses.json``, ``OUT/sizes.json``, ``OUT/metrics.json`` when the folder has a truth (read
only to score, after tracking), ``OUT/track_config.yaml`` and ``OUT/overlay.png``; the config is
``configs/track/upper.yaml`` and ``--no-limits`` turns off exactly its priors.
``--body arm`` is the single-arm mode below (a scene's torso pose and sizes given).

Writes ``OUT/poses.json`` (per frame: shoulder quaternion (w, x, y, z), elbow flexion in degrees,
shoulder / elbow / wrist in world mm, cost, limit field value, iterations, status),
``OUT/metrics.json`` when the scene has truth (inverted fraction, twist / joint errors, fit rate),
the resolved ``OUT/track_config.yaml`` and the figures (``overlay_*.png``, ``view3d.png``,
``errors.png``). Clouds are computed by stereo from the scene's images and cached under
``OUT/clouds/`` unless ``--clouds`` names a folder written by ``armtrack stereo``.
``--no-limits`` runs the same optimiser, data, initialisation and schedule with the shoulder prior
and the elbow range off (``fit.prior=none``); ``--prior`` picks an ablation. The work is
:func:`armtrack.tracker.stages.track_scene`; the model must be a right-shoulder model in the ISB
thorax frame (:func:`armtrack.tracker.stages.check_limits_model`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from armtrack.cli_support import ThreadsOption

__all__ = ["register", "track"]

DEFAULT_SCENE_DIR = "sample_scenes/inverted_arm"


def track(
    scene_dir: Annotated[
        Path | None,
        typer.Argument(help="Rendered scene folder (default: sample_scenes/inverted_arm)."),
    ] = None,
    limits: Annotated[
        Path | None,
        typer.Option("--limits", help="Joint-limit model JSON (armtrack limits fit)."),
    ] = None,
    no_limits: Annotated[
        bool,
        typer.Option("--no-limits", help="Track without the shoulder prior and the elbow range."),
    ] = False,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", "-o", help="Output folder (default: results/track/<scene>[_nolimits])."
        ),
    ] = None,
    config: Annotated[
        Path | None, typer.Option("--config", help="TrackConfig YAML (configs/track/*.yaml).")
    ] = None,
    frames: Annotated[
        str | None, typer.Option("--frames", help="Frames A:B (B exclusive), e.g. 0:10.")
    ] = None,
    clouds: Annotated[
        Path | None,
        typer.Option("--clouds", help="Folder of <frame:06d>.ply clouds from armtrack stereo."),
    ] = None,
    prior: Annotated[
        str | None,
        typer.Option(
            "--prior", help="Ablation: both, shoulder, elbow or none (overrides the config)."
        ),
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Override a config field, KEY=VALUE, e.g. fit.max_iter=20."),
    ] = None,
    body: Annotated[
        str,
        typer.Option(
            "--body",
            help="upper: thorax and both arms, from images alone; arm: the single-arm mode; "
            "auto: arm for a rendered single-arm scene, else upper.",
        ),
    ] = "auto",
    threads: ThreadsOption = None,
) -> None:
    """Track the body in a scene folder; write poses, metrics and figures."""
    from armtrack.cli_support import apply_threads, fail, user_errors
    from armtrack.resources import default_path

    if (limits is None) == (not no_limits):
        fail("give exactly one of --limits MODEL.json or --no-limits")
    if body not in ("auto", "upper", "arm"):
        fail(f"--body: expected auto, upper or arm, got {body!r}")
    root = scene_dir if scene_dir is not None else default_path(DEFAULT_SCENE_DIR)
    if body == "auto":
        body = _body_of(root)
    if body == "upper":
        if prior is not None:
            fail("--prior is for --body arm; the upper body has --limits or --no-limits")
        with user_errors():
            _track_upper(root, limits, no_limits, out, config, frames, clouds, set_, threads)
        return
    with user_errors():
        from armtrack.tracker import stages

        if prior is None and no_limits:
            prior = "none"
        cfg = stages.track_config(config, list(set_ or []), prior=prior)
        model = None if limits is None else stages.load_limits_model(limits)
        stages.check_prior(cfg.fit.prior, model)
        apply_threads(threads, opencv=True)
        if out is None:
            suffix = {"both": "", "none": "_nolimits"}.get(cfg.fit.prior, f"_{cfg.fit.prior}")
            out = default_path("results/track") / f"{root.name}{suffix}"
        run = _track_with_progress(root, out, cfg, model, frames, clouds, limits)
    _print_run(run, root.name, cfg.fit.prior)


def _body_of(root: Path) -> str:
    """``arm`` for a folder rendered from a single-arm scene file, else ``upper``."""
    from armtrack.tracker.synthetic.upper_scene import is_upper_scene_file

    f = root / "scene.yaml"
    if f.is_file() and not is_upper_scene_file(f):
        return "arm"
    return "upper"


def _track_upper(root, limits, no_limits, out, config, frames, clouds, set_, threads):  # type: ignore[no-untyped-def]
    from tqdm import tqdm

    from armtrack.cli_support import apply_threads
    from armtrack.resources import default_path
    from armtrack.tracker import stages
    from armtrack.tracker.stages.upper_track import load_upper_run_config, track_upper_scene

    overrides = list(set_ or [])
    overrides.append(f"track.fit.use_limits={'false' if no_limits else 'true'}")
    cfg = load_upper_run_config(config, overrides)
    model = None if limits is None else stages.load_limits_model(limits)
    apply_threads(threads, opencv=True)
    if out is None:
        out = default_path("results/track") / f"{root.name}{'_nolimits' if no_limits else ''}"
    with tqdm(desc=f"track {root.name}", unit="frame", disable=None) as bar:

        def on_frame(p: object) -> None:
            bar.update(1)
            f = getattr(p, "elbow_flexion_deg", (float("nan"),) * 2)
            bar.set_postfix_str(f"{getattr(p, 'status', '')} flex R {f[0]:.0f}° L {f[1]:.0f}°")

        run = track_upper_scene(
            root,
            out,
            cfg,
            model,
            frames=frames,
            clouds_dir=clouds,
            limits_path=None if limits is None else str(limits),
            on_frame=on_frame,
        )
    _print_upper(run, root.name, "no limits" if no_limits else "limits")


def _print_upper(run, scene: str, label: str) -> None:  # type: ignore[no-untyped-def]
    from rich.table import Table

    from armtrack.cli_support import stdout

    console = stdout()
    counts: dict[str, int] = {}
    for p in run.poses:
        counts[p.status] = counts.get(p.status, 0) + 1
    t = run.timings_s
    console.print(
        f"{run.out_dir}: {len(run.poses)} frames, statuses {counts}; fit "
        f"{t['fit_fps']:.2f} frames/s, end to end {t['end_to_end_fps']:.2f} frame-sets/s"
    )
    m = run.metrics
    if m is None:
        return
    table = Table(title=f"{scene} ({label})")
    table.add_column("metric", no_wrap=True)
    table.add_column("value", justify="right", no_wrap=True)
    for name, value in upper_summary_cells(m).items():
        table.add_row(name, value)
    console.print(table)


def upper_summary_cells(m: dict) -> dict[str, str]:  # type: ignore[type-arg]
    """The headline cells of an upper-body metrics dict (CLI and demo tables)."""

    def num(d: object, key: str = "median", fmt: str = "{:.1f}") -> str:
        v = d.get(key) if isinstance(d, dict) else None
        return "—" if v is None else fmt.format(v)

    right = m["arms"]["right"]
    sizes = m.get("sizes") or {}
    return {
        "half-turn": num(m.get("half_turn"), "rate", "{:.1%}"),
        "backwards elbow": num(m.get("backwards_elbow"), "rate", "{:.1%}"),
        "MPJPE mm": num(m.get("mpjpe_mm"), "mean"),
        "R twist med°": num(right.get("twist_deg")),
        "thorax mm": num(m.get("thorax_position_mm")),
        "thorax °": num(m.get("thorax_orientation_deg")),
        "sizes max %": "—"
        if sizes.get("max_abs_percent") is None
        else f"{sizes['max_abs_percent']:.1f}",
    }


def _track_with_progress(root, out, cfg, model, frames, clouds, limits):  # type: ignore[no-untyped-def]
    from tqdm import tqdm

    from armtrack.tracker.stages import track_scene

    with tqdm(desc=f"track {root.name}", unit="frame", disable=None) as bar:

        def on_frame(p: object) -> None:
            bar.update(1)
            bar.set_postfix_str(
                f"{getattr(p, 'status', '')} flex {getattr(p, 'elbow_flexion_deg', 0):.0f}°"
            )

        return track_scene(
            root,
            out,
            cfg,
            model,
            frames=frames,
            clouds_dir=clouds,
            limits_path=None if limits is None else str(limits),
            on_frame=on_frame,
        )


def _print_run(run, scene: str, prior: str) -> None:  # type: ignore[no-untyped-def]
    from rich.table import Table

    from armtrack.cli_support import stdout

    console = stdout()
    counts: dict[str, int] = {}
    for p in run.poses:
        counts[p.status] = counts.get(p.status, 0) + 1
    console.print(f"{run.out_dir}: {len(run.poses)} frames, statuses {counts}, prior {prior}")
    m = run.metrics
    if m is None:
        return
    t = Table(title=f"{scene} ({prior})")
    cells = {
        "inverted": f"{100 * m['inverted_fraction']:.0f}%",
        "twist med°": f"{m['twist_error_deg_median']:.1f}",
        "twist med° (flex≥30)": f"{m.get('twist_error_deg_median_flexed', float('nan')):.1f}",
        "elbow med mm": f"{m['elbow_error_mm_median']:.1f}",
        "wrist med mm": f"{m['wrist_error_mm_median']:.1f}",
        "fit fps": f"{m['fit_fps']:.1f}",
    }
    for col in cells:
        t.add_column(col, justify="right")
    t.add_row(*cells.values())
    console.print(t)


def register(app: typer.Typer) -> None:
    """Add ``armtrack track`` to the app."""
    app.command("track")(track)
