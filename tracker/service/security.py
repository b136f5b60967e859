"""Who may use the tracking service and what it records: bearer tokens and access logs.

:class:`BearerAuth` and :class:`AccessLog` are plain ASGI middleware. Tokens come from
``ARMTRACK_TOKEN`` or a token file (:func:`read_token_file`: one token per line, optionally
``NAME:TOKEN`` to give a client a name); every path but ``/healthz`` needs
``Authorization: Bearer <token>``. Each request gets a client identity in
``scope["state"]["client"]`` — ``token:NAME`` for a named token, else ``addr:IP`` — which the
session caps count by. Tokens are compared in constant time and never logged or echoed.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import logging
import time
from collections.abc import Awaitable, Callable, Mapping
from pathlib import Path
from typing import Any

from armtrack.errors import InputError
from armtrack.tracker.service.http import send_detail

__all__ = [
    "ACCESS_LOGGER",
    "OPEN_PATHS",
    "TOKEN_ENV",
    "AccessLog",
    "BearerAuth",
    "is_loopback",
    "parse_tokens",
    "read_token_file",
]

_ASGI = Callable[..., Awaitable[None]]

#: Environment variable holding the service's bearer token.
TOKEN_ENV = "ARMTRACK_TOKEN"
#: Paths answered without a token.
OPEN_PATHS = frozenset({"/healthz"})
#: Logger of the access log (one JSON object per request, level INFO).
ACCESS_LOGGER = "armtrack.tracker.service.access"

_MIN_TOKEN_CHARS = 16


def parse_tokens(text: str, source: str) -> dict[str, str]:
    """Tokens of a token file's text → ``{token: client name}`` (``""`` for unnamed ones).

    Lines are ``TOKEN`` or ``NAME:TOKEN``; blank lines and lines starting with ``#`` are skipped.

    Raises:
        InputError: no token, a token shorter than 16 characters or one given twice (the
            message names ``source`` and the line, never the token).

    Example:
        >>> parse_tokens("# lab\\nalice:0123456789abcdefXYZ\\n", "tokens.txt")
        {'0123456789abcdefXYZ': 'alice'}
    """
    out: dict[str, str] = {}
    for i, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, token = line.rpartition(":")
        name, token = (name.strip(), token.strip()) if sep else ("", line)
        if len(token) < _MIN_TOKEN_CHARS or any(c.isspace() for c in token):
            raise InputError(
                f"{source} line {i}: a token must be at least {_MIN_TOKEN_CHARS} characters "
                "without spaces; make one with `python -c 'import secrets; "
                "print(secrets.token_urlsafe(32))'`"
            )
        if token in out:
            raise InputError(f"{source} line {i}: this token is given twice")
        out[token] = name
    if not out:
        raise InputError(f"{source}: no token found; write one token (or NAME:TOKEN) per line")
    return out


def read_token_file(path: Path) -> dict[str, str]:
    """:func:`parse_tokens` of a file.

    Raises:
        InputError: the file is missing or unreadable, or its tokens are bad.
    """
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"--token-file {path}: cannot read it ({err})") from None
    return parse_tokens(text, f"--token-file {path}")


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address or ``localhost``) listens on this machine only."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip().strip("[]")).is_loopback
    except ValueError:
        return False


def _client_addr(scope: Mapping[str, Any]) -> str:
    client = scope.get("client")
    return f"addr:{client[0]}" if client else "addr:unknown"


class BearerAuth:
    """ASGI middleware: 401 with ``WWW-Authenticate: Bearer`` unless the request carries one of
    ``tokens`` (``{token: client name}``; ``None`` or empty: no authentication); sets the
    request's client identity either way."""

    def __init__(self, app: _ASGI, tokens: Mapping[str, str] | None) -> None:
        self.app = app
        self.tokens = [(t.encode(), name) for t, name in (tokens or {}).items()]

    def _identify(self, header: bytes | None) -> tuple[bool, str | None]:
        """(whether the header is a well-formed Bearer header, the token's name if it matches)."""
        if header is None:
            return False, None
        scheme, _, given = header.strip().partition(b" ")
        if scheme.lower() != b"bearer" or not given.strip():
            return False, None
        given = given.strip()
        found = None
        for token, name in self.tokens:  # compare with every token: no early exit
            if hmac.compare_digest(given, token) and found is None:
                found = name
        return True, found

    async def __call__(self, scope: dict[str, Any], receive: _ASGI, send: _ASGI) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        state = scope.setdefault("state", {})
        state["client"] = _client_addr(scope)
        if self.tokens and scope.get("path") not in OPEN_PATHS:
            header = dict(scope.get("headers") or []).get(b"authorization")
            well_formed, name = self._identify(header)
            if name is None:
                if well_formed:
                    challenge = b'Bearer error="invalid_token"'
                    detail = "the bearer token is not valid; check the token you were given"
                else:
                    challenge = b"Bearer"
                    detail = (
                        "authentication required: send the header 'Authorization: Bearer "
                        "<token>' (the server's token: ARMTRACK_TOKEN or --token-file)"
                    )
                await send_detail(send, 401, detail, [(b"www-authenticate", challenge)])
                return
            if name:
                state["client"] = f"token:{name}"
        await self.app(scope, receive, send)


class AccessLog:
    """ASGI middleware: one JSON line per HTTP request on the logger :data:`ACCESS_LOGGER`
    (``time`` (UTC, ISO 8601), ``method``, ``path`` (the route template, e.g.
    ``/v1/sessions/{session_id}``), ``status``, ``duration_ms``, ``client``, ``session``) — never
    headers, query strings or bodies. Place it outermost (it sees the 401s and 413s too)."""

    def __init__(self, app: _ASGI, clock: Callable[[], float] = time.perf_counter) -> None:
        self.app, self.clock = app, clock
        self.log = logging.getLogger(ACCESS_LOGGER)

    async def __call__(self, scope: dict[str, Any], receive: _ASGI, send: _ASGI) -> None:
        if scope["type"] != "http" or not self.log.isEnabledFor(logging.INFO):
            await self.app(scope, receive, send)
            return
        t0 = self.clock()
        status = 500

        async def tracked_send(message: dict[str, Any]) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, tracked_send)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "(unmatched)"
            params = scope.get("path_params") or {}
            state = scope.get("state") or {}
            record = {
                "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "method": scope.get("method"),
                "path": template,
                "status": status,
                "duration_ms": round((self.clock() - t0) * 1000.0, 3),
                "client": state.get("client") or _client_addr(scope),
                "session": params.get("session_id") or state.get("session"),
            }
            self.log.info(json.dumps(record))
