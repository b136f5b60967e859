"""``armtrack render``: render a scene file into a scene folder (images, depth, labels, truth).

Re-runs skip frames whose files are all present (unless ``--overwrite``); ``truth.json`` is
rewritten at the end, merged with the frames already there. The work is
:func:`armtrack.tracker.stages.render_scene_file`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from armtrack.cli_support import ThreadsOption

__all__ = ["register", "render"]

DEFAULT_SCENE = "sample_scenes/inverted_arm/scene.yaml"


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
    threads: ThreadsOption = None,
) -> None:
    """Render SCENE_FILE from every camera of its rig into a scene folder."""
    from armtrack.cli_support import apply_threads, stderr, user_errors
    from armtrack.resources import default_path

    scene_file = scene_file if scene_file is not None else default_path(DEFAULT_SCENE)
    overrides = list(set_ or []) + ([f"seed={seed}"] if seed is not None else [])
    with user_errors():
        from tqdm import tqdm

        from armtrack.tracker.stages import render_scene_file

        apply_threads(threads, opencv=True)
        with tqdm(desc=f"render {scene_file}", unit="frame", disable=None) as bar:
            scene, out_dir, result = render_scene_file(
                scene_file,
                out,
                frames=frames,
                overrides=overrides,
                overwrite=overwrite,
                depth=not no_depth,
                on_frame=lambda _: bar.update(1),
            )
    if result.stale:
        stderr().print(
            f"warning: frames {result.stale[0]}…{result.stale[-1]} in {out_dir} belong to the "
            "previous scene",
            markup=False,
        )
    done = sorted((*result.rendered, *result.skipped))
    span = f", frames {done[0]}…{done[-1]}" if done else ""
    typer.echo(
        f"{out_dir}: rendered {len(result.rendered)} frame(s), skipped {len(result.skipped)} "
        f"already done, {len(scene.rig.names)} camera(s){span}"
    )


def register(app: typer.Typer) -> None:
    """Add ``armtrack render`` to the app."""
    app.command("render")(render)
