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

__all__ = ["check_port", "parse_limits_specs", "register", "serve"]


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
    from armtrack.cli_support import fail, stderr, user_errors

    with user_errors():
        specs = parse_limits_specs(list(limits or []))
        for spec, path in zip(limits or [], specs.values(), strict=True):
            if not path.is_file():  # before the heavy imports: a typo fails at once
                fail(f"--limits {spec}: model file not found; fit one with `armtrack limits fit`")
        check_port(host, port)
        from armtrack.tracker.service import create_app
        from armtrack.tracker.stages import track_config

        cfg = track_config(config)
        app = create_app(
            specs,
            cfg,
            int(max_request_mb * 1024 * 1024),
            max_sessions=max_sessions,
            fit_workers=workers,
            threads=threads,
        )
    import uvicorn

    names = ", ".join(specs) or "none (sessions track without limits)"
    stderr().print(f"armtrack serve: models {names}; http://{host}:{port}/docs", markup=False)
    uvicorn.run(app, host=host, port=port, log_level=log_level)


def check_port(host: str, port: int) -> None:
    """Raise :class:`armtrack.errors.InputError` when ``host:port`` cannot be listened on (in use,
    or an address of another machine); port 0 (any free port) always passes."""
    import socket

    from armtrack.errors import InputError

    if port == 0:
        return
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except OSError as err:
        raise InputError(f"--host {host}: not an address of this machine ({err})") from None
    family, kind, proto, _, addr = infos[0]
    with socket.socket(family, kind, proto) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
        try:
            sock.bind(addr)
        except OSError as err:
            reason = err.strerror or str(err)
            raise InputError(
                f"--port {port}: cannot listen on {host}:{port} ({reason}); stop the other "
                "server or choose another --port"
            ) from None


def register(app: typer.Typer) -> None:
    """Add ``armtrack serve`` to the app."""
    app.command("serve")(serve)
