"""``armtrack track``: fit the arm to every frame of a rendered scene, with or without joint limits.

    armtrack track [SCENE_DIR] --limits MODEL.json | --no-limits [-o OUT] [--config FILE]
                   [--frames A:B] [--clouds DIR] [--prior both|shoulder|elbow|none] [--set K=V]

Writes ``OUT/poses.json`` (per frame: shoulder quaternion (w, x, y, z), elbow flexion in degrees,
shoulder / elbow / wrist in world mm, cost, limit field value, iterations, status),
``OUT/metrics.json`` when the scene has truth (inverted fraction, twist / joint errors, fit rate),
the resolved ``OUT/track_config.yaml`` and the figures (``overlay_*.png``, ``view3d.png``,
``errors.png``). Clouds are computed by stereo from the scene's images and cached under
``OUT/clouds/`` unless ``--clouds`` names a folder written by ``armtrack stereo``.
``--no-limits`` runs the same optimiser, data, initialisation and schedule with the shoulder prior
and the elbow range off (``fit.prior=none``); ``--prior`` picks an ablation.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["register", "track"]

DEFAULT_SCENE_DIR = Path("sample_scenes/inverted_arm")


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
) -> None:
    """Track the arm in a scene folder; write poses, metrics and figures."""
    from armtrack.tracker.cli.render import parse_frames
    from armtrack.tracker.fitting.sequence import TrackConfig, track_scene
    from armtrack.tracker.synthetic.scene_dir import SceneDir, SceneDirError
    from rich.console import Console
    from rich.table import Table
    from tqdm import tqdm

    from armtrack.config import ConfigError, load_config
    from armtrack.resources import default_path

    if (limits is None) == (not no_limits):
        typer.echo("error: give exactly one of --limits MODEL.json or --no-limits", err=True)
        raise typer.Exit(2)
    root = scene_dir if scene_dir is not None else default_path(str(DEFAULT_SCENE_DIR))
    overrides = list(set_ or [])
    if no_limits:
        overrides.append("fit.prior=none")
    if prior is not None:
        if prior not in ("both", "shoulder", "elbow", "none"):
            typer.echo(
                f"error: --prior: expected both, shoulder, elbow or none, got {prior!r}", err=True
            )
            raise typer.Exit(2)
        overrides.append(f"fit.prior={prior}")
    try:
        cfg = load_config(TrackConfig, config, overrides)
    except ConfigError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    model = None
    if limits is not None:
        from armtrack.limits.model import JointLimitModel, ModelFileError

        try:
            model = JointLimitModel.load(limits, side="right")
        except (ModelFileError, OSError, ValueError) as err:
            typer.echo(f"error: {limits}: {err}", err=True)
            raise typer.Exit(2) from None
    elif cfg.fit.prior in ("shoulder", "both"):
        typer.echo(
            f"error: fit.prior={cfg.fit.prior} needs --limits MODEL.json (or use --no-limits)",
            err=True,
        )
        raise typer.Exit(2)
    sd = SceneDir(root)
    try:
        rig = sd.rig()
    except SceneDirError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    available = sd.frames(rig.names[0])
    if not available:
        typer.echo(f"error: {root}: no images under images/{rig.names[0]}/", err=True)
        raise typer.Exit(2)
    selected = list(parse_frames(frames, max(available) + 1))
    if out is None:
        suffix = (
            ""
            if cfg.fit.prior == "both"
            else f"_{'nolimits' if cfg.fit.prior == 'none' else cfg.fit.prior}"
        )
        out = default_path("results/track") / f"{root.name}{suffix}"
    bar = tqdm(
        total=len([f for f in selected if f in set(available)]),
        desc=f"track {root.name}",
        unit="frame",
        disable=None,
    )

    def on_frame(p: object) -> None:
        bar.update(1)
        bar.set_postfix_str(
            f"{getattr(p, 'status', '')} flex {getattr(p, 'elbow_flexion_deg', 0):.0f}°"
        )

    try:
        run = track_scene(
            root,
            out,
            cfg,
            model,
            frames=selected,
            clouds_dir=clouds,
            limits_path=None if limits is None else str(limits),
            on_frame=on_frame,
        )
    except SceneDirError as err:
        bar.close()
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    bar.close()
    console = Console()
    counts: dict[str, int] = {}
    for p in run.poses:
        counts[p.status] = counts.get(p.status, 0) + 1
    console.print(f"{out}: {len(run.poses)} frames, statuses {counts}, prior {cfg.fit.prior}")
    if run.metrics is not None:
        m = run.metrics
        t = Table(title=f"{root.name} ({cfg.fit.prior})")
        for col in (
            "inverted",
            "twist med°",
            "twist med° (flex≥30)",
            "elbow med mm",
            "wrist med mm",
            "fit fps",
        ):
            t.add_column(col, justify="right")
        t.add_row(
            f"{100 * m['inverted_fraction']:.0f}%",
            f"{m['twist_error_deg_median']:.1f}",
            f"{m.get('twist_error_deg_median_flexed', float('nan')):.1f}",
            f"{m['elbow_error_mm_median']:.1f}",
            f"{m['wrist_error_mm_median']:.1f}",
            f"{m['fit_fps']:.1f}",
        )
        console.print(t)


def register(app: typer.Typer) -> None:
    """Add ``armtrack track`` to the app."""
    app.command("track")(track)
