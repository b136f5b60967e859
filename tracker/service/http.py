"""HTTP plumbing of the tracking service: the body size limit, JSON answers, OpenAPI helpers.

:class:`BodySizeLimit` is plain ASGI middleware (it must see the raw byte stream to stop a
chunked upload as soon as it passes the limit); the rest are small helpers of
:mod:`armtrack.tracker.service.app`.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Awaitable, Callable, Mapping
from typing import Any

import orjson
import torch
from pydantic import BaseModel
from starlette.requests import Request
from starlette.responses import Response

from armtrack.tracker.service.parse import ServiceError

__all__ = [
    "BodySizeLimit",
    "BodyTimeout",
    "client_of",
    "doc_body",
    "error_response",
    "format_validation",
    "int_field",
    "json_field",
    "json_response",
    "media_type",
    "thread_setter",
]

_ASGI = Callable[..., Awaitable[None]]


class _BodyTooLarge(Exception):
    pass


async def send_detail(
    send: _ASGI, status: int, detail: str, headers: list[tuple[bytes, bytes]] | None = None
) -> None:
    """Answer ``status`` with ``{"detail": ...}`` as JSON, with extra ``headers``, from ASGI
    middleware (before any app has answered)."""
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                *(headers or []),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


async def _reply_and_close(send: _ASGI, status: int, detail: str) -> None:
    """:func:`send_detail` closing the connection (the body was not, or not wholly, read)."""
    await send_detail(send, status, detail, [(b"connection", b"close")])


async def _run_app(
    app: _ASGI, scope: dict[str, Any], receive: _ASGI, send: _ASGI, error: type[Exception]
) -> bool:
    """Run ``app``; ``True`` when ``receive`` raised ``error`` before the app started its
    response (the caller answers instead), ``False`` when the app finished; ``error`` raised
    after the response started propagates (nothing else can be sent)."""
    started = False

    async def tracked_send(message: dict[str, Any]) -> None:
        nonlocal started
        if message["type"] == "http.response.start":
            started = True
        await send(message)

    try:
        await app(scope, receive, tracked_send)
    except error:
        if started:
            raise
        return True
    return False


class BodySizeLimit:
    """ASGI middleware: 413 for bodies over the path's limit — at once from ``Content-Length``,
    else while streaming (chunked bodies are counted as they arrive).

    Args:
        app: the wrapped ASGI app.
        limit: bytes, for every path not in ``routes`` (``--max-request-mb``).
        routes: exact path → ``(limit bytes, the option that sets it)``.
    """

    def __init__(
        self, app: _ASGI, limit: int, routes: Mapping[str, tuple[int, str]] | None = None
    ) -> None:
        self.app, self.limit = app, int(limit)
        self.routes = {p: (int(n), opt) for p, (n, opt) in (routes or {}).items()}

    def limit_for(self, path: str) -> tuple[int, str]:
        """(the body limit in bytes of ``path``, the ``armtrack serve`` option setting it)."""
        return self.routes.get(path, (self.limit, "--max-request-mb"))

    async def _reply_413(self, send: _ASGI, size: str, path: str) -> None:
        limit, option = self.limit_for(path)
        await _reply_and_close(
            send,
            413,
            f"request body too large ({size}); the limit of {path} is {limit} bytes (armtrack "
            f"serve {option}); send fewer or smaller items per request",
        )

    async def __call__(self, scope: dict[str, Any], receive: _ASGI, send: _ASGI) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        path = str(scope.get("path", ""))
        limit, _ = self.limit_for(path)
        if length is not None and length.strip().isdigit() and int(length) > limit:
            await self._reply_413(send, f"Content-Length {int(length)} bytes", path)
            return
        received = 0

        async def limited_receive() -> dict[str, Any]:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise _BodyTooLarge
            return message

        if await _run_app(self.app, scope, limited_receive, send, _BodyTooLarge):
            await self._reply_413(send, f"more than {limit} bytes streamed", path)


class _BodyTimedOut(Exception):
    pass


class BodyTimeout:
    """ASGI middleware: 408 (and the connection closed) when a request's body has not fully
    arrived ``timeout_s`` seconds after the app started reading it — a client that sends its
    body slowly, or stops half-way, would otherwise hold its connection and its request's memory
    for ever. The clock starts at the app's first read, so requests waiting for a session's lock
    are not counted; reads after the body's end (waiting for a disconnect) are not limited.

    Args:
        app: the wrapped ASGI app.
        timeout_s: seconds (``None``: no limit).
    """

    def __init__(self, app: _ASGI, timeout_s: float | None) -> None:
        self.app, self.timeout_s = app, timeout_s

    async def __call__(self, scope: dict[str, Any], receive: _ASGI, send: _ASGI) -> None:
        if scope["type"] != "http" or self.timeout_s is None:
            await self.app(scope, receive, send)
            return
        loop = asyncio.get_running_loop()
        deadline: float | None = None
        body_done = False

        async def timed_receive() -> dict[str, Any]:
            nonlocal deadline, body_done
            if body_done:
                return await receive()
            if deadline is None:
                deadline = loop.time() + float(self.timeout_s)  # type: ignore[arg-type]
            try:
                message = await asyncio.wait_for(receive(), max(deadline - loop.time(), 0.0))
            except TimeoutError:
                raise _BodyTimedOut from None
            if message["type"] != "http.request" or not message.get("more_body", False):
                body_done = True
            return message

        if await _run_app(self.app, scope, timed_receive, send, _BodyTimedOut):
            await _reply_and_close(
                send,
                408,
                f"request body not received within {self.timeout_s:g} s; send the whole body at "
                "once (or raise the server's body timeout)",
            )


def json_response(content: Any, status: int = 200) -> Response:
    """A JSON response (:func:`orjson.dumps`: numpy arrays allowed; NaN and ±inf become ``null``)."""
    body = orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY)
    return Response(body, status_code=status, media_type="application/json")


def error_response(status: int, message: str) -> Response:
    return json_response({"detail": message}, status)


def client_of(request: Request) -> str:
    """The request's client identity (``token:NAME`` or ``addr:IP``, set by
    :class:`armtrack.tracker.service.security.BearerAuth`): the owner of the sessions it opens."""
    return str(getattr(request.state, "client", "") or "")


def media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def doc_body(registry: dict[str, Any], content: Mapping[str, type[BaseModel] | dict]) -> dict:
    """``openapi_extra`` declaring a request body documented by pydantic models (or raw schemas)
    that the route parses itself."""
    out: dict[str, Any] = {}
    for media, model in content.items():
        if isinstance(model, dict):
            out[media] = {"schema": model}
            continue
        schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
        registry.update(schema.pop("$defs", {}))
        registry[model.__name__] = schema
        out[media] = {"schema": {"$ref": f"#/components/schemas/{model.__name__}"}}
    return {"requestBody": {"required": True, "content": out}}


def thread_setter(threads: int | None) -> Callable[[], None]:
    """A function that sets torch's intra-op threads of the calling thread to ``threads``.

    Some builds (OpenMP) keep the count per thread, a new one starting from ``OMP_NUM_THREADS``
    or the core count; so every worker thread sets it before its torch calls (a no-op when it
    already has that count).
    """

    def set_threads() -> None:
        if threads is not None and torch.get_num_threads() != threads:
            torch.set_num_threads(int(threads))

    return set_threads


def int_field(value: str, name: str) -> int:
    try:
        return int(value)
    except ValueError:
        raise ServiceError(422, f"{name}: expected an integer, got {value!r}") from None


def json_field(value: str, name: str) -> Any:
    try:
        return json.loads(value)
    except json.JSONDecodeError as err:
        raise ServiceError(422, f"{name}: not valid JSON ({err.msg})") from None


def format_validation(errors: Any) -> str:
    parts = []
    for e in errors:
        loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body") or "(body)"
        if e.get("type") == "extra_forbidden":
            parts.append(f"unknown key {loc!r}: remove it or check its spelling")
        else:
            parts.append(f"{loc}: {e.get('msg')}")
    return "invalid request — " + "; ".join(parts)
