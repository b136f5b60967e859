"""``armtrack track``: fit the arm to every frame of a rendered scene, with or without joint limits.

    armtrack track [SCENE_DIR] --limits MODEL.json | --no-limits [-o OUT] [--config FILE]
                   [--frames A:B] [--clouds DIR] [--prior both|shoulder|elbow|none] [--set K=V]
                   [--threads N]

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
    threads: ThreadsOption = None,
) -> None:
    """Track the arm in a scene folder; write poses, metrics and figures."""
    from armtrack.cli_support import apply_threads, fail, user_errors
    from armtrack.resources import default_path

    if (limits is None) == (not no_limits):
        fail("give exactly one of --limits MODEL.json or --no-limits")
    with user_errors():
        from armtrack.tracker import stages

        if prior is None and no_limits:
            prior = "none"
        cfg = stages.track_config(config, list(set_ or []), prior=prior)
        model = None if limits is None else stages.load_limits_model(limits)
        stages.check_prior(cfg.fit.prior, model)
        apply_threads(threads, opencv=True)
        root = scene_dir if scene_dir is not None else default_path(DEFAULT_SCENE_DIR)
        if out is None:
            suffix = {"both": "", "none": "_nolimits"}.get(cfg.fit.prior, f"_{cfg.fit.prior}")
            out = default_path("results/track") / f"{root.name}{suffix}"
        run = _track_with_progress(root, out, cfg, model, frames, clouds, limits)
    _print_run(run, root.name, cfg.fit.prior)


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
