"""``armtrack serve``: the tracking service over HTTP (FastAPI + uvicorn).

    armtrack serve [--host 127.0.0.1] [--port 8000] [--limits [NAME=]MODEL.json ...]
                   [--config TRACK.yaml] [--max-request-mb 64] [--threads 1] [--workers N]
                   [--token-file TOKENS] [--session-ttl-s 3600] [--session-idle-s 600]
                   [--max-sessions 64] [--max-sessions-per-client 8] [--shutdown-timeout-s 60]
                   [--max-limits-mb MB] [--max-session-mb 1] [--fit-timeout-s S]
                   [--fit-nice N]

Serves joint-limit queries (``/v1/limits/check``, ``/v1/limits/project``) against the models
given with ``--limits`` (repeatable; the name defaults to the file's stem; the first is the
default model) and tracking sessions (``/v1/sessions``) with the TrackConfig of ``--config`` as
the base of every session. The API is described at ``/docs`` and ``/openapi.json``; see
:mod:`armtrack.tracker.service`. ``--threads`` (default 1) sets torch's and OpenCV's threads: each
concurrent fit then uses one core; ``--workers`` is how many frames are fitted at once, in as
many worker processes, whose CPU priority ``--fit-nice`` lowers so that the limit checks keep
their latency while sessions fit.

Security: every endpoint but ``/healthz`` needs ``Authorization: Bearer <token>`` when a token
is set (``$ARMTRACK_TOKEN`` or ``--token-file``); without one the server listens on loopback
only. Access logs are JSON lines on stderr (``--no-access-log`` to silence). On SIGINT/SIGTERM
uvicorn stops accepting connections and waits up to ``--shutdown-timeout-s`` for running
requests (fits included) to answer.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = [
    "check_port",
    "enable_access_log",
    "parse_limits_specs",
    "register",
    "serve",
    "service_tokens",
]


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
    token_file: Annotated[
        Path | None,
        typer.Option(
            "--token-file",
            help="Bearer tokens, one per line (or NAME:TOKEN); default: $ARMTRACK_TOKEN. "
            "Required to listen on a non-loopback address.",
        ),
    ] = None,
    max_sessions_per_client: Annotated[
        int,
        typer.Option("--max-sessions-per-client", help="Open sessions per client.", min=1),
    ] = 8,
    session_ttl_s: Annotated[
        float, typer.Option("--session-ttl-s", help="Session lifetime, seconds.", min=1.0)
    ] = 3600.0,
    session_idle_s: Annotated[
        float, typer.Option("--session-idle-s", help="Session idle timeout, seconds.", min=1.0)
    ] = 600.0,
    access_log: Annotated[
        bool,
        typer.Option("--access-log/--no-access-log", help="One JSON line per request on stderr."),
    ] = True,
    max_limits_mb: Annotated[
        float | None,
        typer.Option(
            "--max-limits-mb",
            help="Largest limits/check and limits/project body in MiB (default: --max-request-mb).",
            min=0.01,
        ),
    ] = None,
    max_session_mb: Annotated[
        float,
        typer.Option("--max-session-mb", help="Largest POST /v1/sessions body in MiB.", min=0.01),
    ] = 1.0,
    fit_timeout_s: Annotated[
        float | None,
        typer.Option(
            "--fit-timeout-s",
            help="A frame's fit budget in seconds (504 beyond, the session unchanged); "
            "default: none.",
            min=0.001,
        ),
    ] = None,
    fit_nice: Annotated[
        int | None,
        typer.Option(
            "--fit-nice",
            help="CPU niceness added to the fit worker processes (os.nice; 0: the server's "
            "priority), so that the limit checks keep their latency while sessions fit; "
            "default: create_app's fit_nice (10).",
            min=0,
            max=19,
        ),
    ] = None,
    fit_idle: Annotated[
        bool,
        typer.Option(
            "--fit-idle/--no-fit-idle",
            help="Run the fit worker processes in Linux's idle scheduling class (SCHED_IDLE): "
            "fits take only the CPU time that request handlers leave.",
        ),
    ] = True,
    inline_check_max: Annotated[
        int | None,
        typer.Option(
            "--inline-check-max",
            help="Limit checks of at most this many orientations (without distances) are "
            "answered on the event loop rather than in a thread, which keeps their latency "
            "under concurrent load (0: always in a thread); default: create_app's (16384).",
            min=0,
        ),
    ] = None,
    body_timeout_s: Annotated[
        float,
        typer.Option(
            "--body-timeout-s",
            help="A request whose body has not arrived within this many seconds of being read "
            "answers 408.",
            min=0.001,
        ),
    ] = 60.0,
    shutdown_timeout_s: Annotated[
        float,
        typer.Option(
            "--shutdown-timeout-s",
            help="On SIGINT/SIGTERM, wait this long for running requests (fits) to finish.",
            min=0.0,
        ),
    ] = 60.0,
) -> None:
    """Serve joint-limit queries and tracking sessions over HTTP (see /docs)."""
    from armtrack.cli_support import fail, stderr, user_errors

    with user_errors():
        tokens = service_tokens(token_file)
        if not tokens and not _is_loopback(host):
            fail(
                f"--host {host}: refusing to listen on a non-loopback address without a token; "
                "set ARMTRACK_TOKEN or pass --token-file"
            )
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
            _mib(max_request_mb),
            max_sessions=max_sessions,
            fit_workers=workers,
            threads=threads,
            tokens=tokens,
            max_sessions_per_client=max_sessions_per_client,
            session_ttl_s=session_ttl_s,
            session_idle_s=session_idle_s,
            max_limits_bytes=None if max_limits_mb is None else _mib(max_limits_mb),
            max_session_bytes=min(_mib(max_session_mb), _mib(max_request_mb)),
            fit_timeout_s=fit_timeout_s,
            body_timeout_s=body_timeout_s,
            **({} if fit_nice is None else {"fit_nice": fit_nice}),
            fit_idle=fit_idle,
            **({} if inline_check_max is None else {"inline_check_max": inline_check_max}),
        )
    import uvicorn

    from armtrack.threads import cap_malloc_arenas

    cap_malloc_arenas(2)  # the request threads' arenas would grow the server's memory for minutes
    if access_log:
        enable_access_log()
    names = ", ".join(specs) or "none (sessions track without limits)"
    auth = "bearer token" if tokens else "none (loopback only)"
    stderr().print(
        f"armtrack serve: models {names}; authentication {auth}; http://{host}:{port}/docs",
        markup=False,
    )
    uvicorn.run(
        app,
        host=host,
        port=port,
        log_level=log_level,
        access_log=False,  # uvicorn's would log query strings; ours is the JSON access log
        timeout_graceful_shutdown=shutdown_timeout_s,
    )


def _mib(mb: float) -> int:
    return max(1024, int(mb * 1024 * 1024))


def _is_loopback(host: str) -> bool:
    from armtrack.tracker.service.security import is_loopback

    return is_loopback(host)


def service_tokens(token_file: Path | None) -> dict[str, str]:
    """The accepted bearer tokens, ``{token: client name}``: those of ``token_file``, else
    ``$ARMTRACK_TOKEN`` (one unnamed token), else none.

    Raises:
        InputError: an unreadable token file, or a bad token (the message never shows it).
    """
    import os

    from armtrack.tracker.service.security import TOKEN_ENV, parse_tokens, read_token_file

    if token_file is not None:
        return read_token_file(token_file)
    env = os.environ.get(TOKEN_ENV, "").strip()
    return parse_tokens(env, f"${TOKEN_ENV}") if env else {}


def enable_access_log() -> None:
    """Send the service's JSON access log (logger ``armtrack.tracker.service.access``) to
    stderr, one line per request."""
    import logging
    import sys

    from armtrack.tracker.service.security import ACCESS_LOGGER

    logger = logging.getLogger(ACCESS_LOGGER)
    if not any(getattr(h, "_armtrack_access", False) for h in logger.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        handler._armtrack_access = True  # type: ignore[attr-defined]
        logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False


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
