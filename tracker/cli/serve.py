"""``armtrack serve``: the tracking service over HTTP (FastAPI + uvicorn).

    armtrack serve [--host 127.0.0.1] [--port 8000] [--limits [NAME=]MODEL.json ...]
                   [--config TRACK.yaml] [--max-request-mb 64] [--threads 1] [--workers N]

Serves joint-limit queries (``/v1/limits/check``, ``/v1/limits/project``) against the models
given with ``--limits`` (repeatable; the name defaults to the file's stem; the first is the
default model) and tracking sessions (``/v1/sessions``) with the TrackConfig of ``--config`` as
the base of every session. The API is described at ``/docs`` and ``/openapi.json``; see
:mod:`armtrack.tracker.service`. ``--threads`` (default 1) sets torch's and OpenCV's threads: each
concurrent fit then uses one core; ``--workers`` is how many frames are fitted at once.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["parse_limits_specs", "register", "serve"]


def parse_limits_specs(specs: list[str]) -> dict[str, Path]:
    """``["NAME=PATH", "PATH", ...]`` → ``{name: path}`` (a bare path is named by its stem).

    Raises:
        ValueError: an empty name or path, or a name given twice.

    Example:
        >>> parse_limits_specs(["results/demo/shoulder_model.json", "left=models/l.json"])
        {'shoulder_model': PosixPath('results/demo/shoulder_model.json'), 'left': PosixPath('models/l.json')}
    """
    out: dict[str, Path] = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep:
            name, path = Path(spec).stem, spec
        name, path = name.strip(), path.strip()
        if not name or not path or "/" in name:
            raise ValueError(
                f"--limits {spec!r}: expected MODEL.json or NAME=MODEL.json (NAME without '/')"
            )
        if name in out:
            raise ValueError(
                f"--limits {spec!r}: the model name {name!r} is given twice; name them NAME=PATH"
            )
        out[name] = Path(path)
    return out


def serve(
    host: Annotated[str, typer.Option("--host", help="Address to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", help="TCP port.", min=0, max=65535)] = 8000,
    limits: Annotated[
        list[str] | None,
        typer.Option(
            "--limits",
            help="Joint-limit model JSON, optionally NAME=PATH; repeatable; the first is the "
            "default model.",
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option("--config", help="Base TrackConfig YAML of every session."),
    ] = None,
    max_request_mb: Annotated[
        float,
        typer.Option(
            "--max-request-mb", help="Largest request body in MiB (413 beyond).", min=0.01
        ),
    ] = 64.0,
    threads: Annotated[
        int,
        typer.Option("--threads", help="torch and OpenCV threads (process-wide).", min=1),
    ] = 1,
    workers: Annotated[
        int | None,
        typer.Option("--workers", help="Frames fitted at once (default: CPUs, at most 4).", min=1),
    ] = None,
    max_sessions: Annotated[
        int, typer.Option("--max-sessions", help="Open sessions allowed at once.", min=1)
    ] = 64,
    log_level: Annotated[
        str, typer.Option("--log-level", help="uvicorn log level (info, warning, ...).")
    ] = "info",
) -> None:
    """Serve joint-limit queries and tracking sessions over HTTP (see /docs)."""
    try:
        specs = parse_limits_specs(list(limits or []))
    except ValueError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    for name, path in specs.items():  # before the heavy imports: a typo fails at once
        if not path.is_file():
            typer.echo(
                f"error: --limits {name}={path}: model file not found; fit one with "
                "`armtrack limits fit`",
                err=True,
            )
            raise typer.Exit(2)
    import uvicorn
    from armtrack.limits.model import ModelFileError
    from armtrack.tracker.fitting.sequence import TrackConfig
    from armtrack.tracker.service import create_app

    from armtrack.config import ConfigError, load_config

    try:
        cfg = load_config(TrackConfig, config)
    except ConfigError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    try:
        app = create_app(
            specs,
            cfg,
            int(max_request_mb * 1024 * 1024),
            max_sessions=max_sessions,
            fit_workers=workers,
            threads=threads,
        )
    except (ModelFileError, OSError, ValueError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    names = ", ".join(specs) or "none (sessions track without limits)"
    typer.echo(f"armtrack serve: models {names}; http://{host}:{port}/docs", err=True)
    uvicorn.run(app, host=host, port=port, log_level=log_level)


def register(app: typer.Typer) -> None:
    """Add ``armtrack serve`` to the app."""
    app.command("serve")(serve)
