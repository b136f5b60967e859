"""``armtrack render``: render a scene file into a scene folder (images, depth, labels, truth).

Re-runs skip frames whose files are all present (unless ``--overwrite``); ``truth.json`` is
rewritten at the end, merged with the frames already there.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["parse_frames", "register", "render"]

DEFAULT_SCENE = Path("sample_scenes/inverted_arm/scene.yaml")


def parse_frames(spec: str | None, n_frames: int) -> range:
    """``"A:B"`` (either end optional, B exclusive, clipped to the scene) or ``"A"`` → frames
    (:func:`armtrack.tracker.experiments.experiment.parse_frame_range`).

    Raises:
        typer.BadParameter: not of the form ``A:B`` with integers, or an empty range.
    """
    from armtrack.tracker.experiments.experiment import parse_frame_range

    try:
        return parse_frame_range(spec, n_frames)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None


def render(
    scene_file: Annotated[
        Path | None,
        typer.Argument(help="Scene YAML (default: sample_scenes/inverted_arm/scene.yaml)."),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", "-o", help="Output scene folder (default: results/scenes/<scene name>)."
        ),
    ] = None,
    frames: Annotated[
        str | None, typer.Option("--frames", help="Frames A:B to render (B exclusive), e.g. 0:10.")
    ] = None,
    seed: Annotated[
        int | None, typer.Option("--seed", help="Override the scene's noise seed.")
    ] = None,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite", help="Re-render frames already there (and accept a changed scene)."
        ),
    ] = False,
    no_depth: Annotated[bool, typer.Option("--no-depth", help="Do not write depth PNGs.")] = False,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set", help="Override a scene field, KEY=VALUE (repeatable), e.g. noise_sigma=2."
        ),
    ] = None,
) -> None:
    """Render SCENE_FILE from every camera of its rig into a scene folder."""
    from armtrack.tracker.synthetic.scene import load_scene, render_scene
    from tqdm import tqdm

    from armtrack.config import ConfigError
    from armtrack.resources import default_path

    scene_file = scene_file if scene_file is not None else default_path(str(DEFAULT_SCENE))
    overrides = list(set_ or []) + ([f"seed={seed}"] if seed is not None else [])
    try:
        scene = load_scene(scene_file, overrides)
    except ConfigError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    cfg = scene.config
    out_dir = out if out is not None else Path("results") / "scenes" / cfg.name
    frame_range = parse_frames(frames, cfg.n_frames)
    bar = tqdm(total=len(frame_range), desc=f"render {cfg.name}", unit="frame", disable=None)
    try:
        result = render_scene(
            scene,
            out_dir,
            frame_range,
            overwrite=overwrite,
            depth=not no_depth,
            keep_scene_file=scene_file,
            on_frame=lambda _: bar.update(1),
        )
    except ValueError as err:
        bar.close()
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    bar.close()
    if result.stale:
        typer.echo(
            f"warning: frames {result.stale[0]}…{result.stale[-1]} in {out_dir} belong to the "
            "previous scene",
            err=True,
        )
    typer.echo(
        f"{out_dir}: rendered {len(result.rendered)} frame(s), skipped {len(result.skipped)} "
        f"already done, {len(scene.rig.names)} camera(s), frames {frame_range.start}…"
        f"{frame_range.stop - 1}"
    )


def register(app: typer.Typer) -> None:
    """Add ``armtrack render`` to the app."""
    app.command("render")(render)
