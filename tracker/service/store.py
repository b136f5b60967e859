"""The open sessions of the service by id: lifetimes (TTL, idle timeout), caps, ownership.

See :class:`SessionStore`; the sessions themselves are
:class:`armtrack.tracker.service.sessions.Session` or
:class:`armtrack.tracker.service.workers.RemoteSession`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from armtrack.tracker.service.parse import ServiceError

__all__ = ["RETRY_BACKOFF_S", "SessionStore"]

log = logging.getLogger(__name__)


#: Seconds a client is told to wait (``Retry-After``) when every session it could wait for is
#: busy fitting.
RETRY_BACKOFF_S = 30
_EXPIRED_MEMORY = 4096  # ids of expired sessions remembered (410 instead of 404)


@dataclass(eq=False)
class _Entry:
    session: Any
    client: str
    opened: float
    used: float


class SessionStore:
    """The open sessions by id (thread-safe), with lifetimes and caps.

    A session expires ``ttl_s`` seconds after it was opened, or ``idle_s`` seconds after its
    last request (a session fitting a frame never expires mid-fit: it is checked again after).
    Expiry is checked on every access and by :meth:`sweep` (the app runs it periodically);
    an expired session answers 410, an id never created (or deleted) 404. At most
    ``max_sessions`` are open in all and ``per_client`` per client identity (see
    :mod:`armtrack.tracker.service.security`); beyond, 429 with ``Retry-After``: the seconds
    until the earliest idle session that would make room expires, else
    :data:`RETRY_BACKOFF_S`.

    A session belongs to the client that opened it: :meth:`get` and :meth:`remove` given
    another client's identity answer 404, as for an id never created (not 403, and not 410
    after expiry: another client learns nothing of a session's existence).

    Args:
        max_sessions: open sessions in all.
        per_client: open sessions per client (``None``: ``max_sessions``).
        ttl_s: lifetime of a session, seconds.
        idle_s: idle timeout, seconds.
        clock: monotonic seconds (injectable for tests).
        on_close: called with each session that expires or is removed (e.g. to drop its state
            in a worker process); must not block.

    Raises (from :meth:`add` / :meth:`get` / :meth:`remove`):
        ServiceError: 429 when full, 404 for an unknown id, 410 for an expired one.
    """

    def __init__(
        self,
        max_sessions: int = 64,
        *,
        per_client: int | None = None,
        ttl_s: float = 3600.0,
        idle_s: float = 600.0,
        clock: Callable[[], float] = time.monotonic,
        on_close: Callable[[Any], None] | None = None,
    ) -> None:
        if max_sessions < 1:
            raise ValueError(f"max_sessions: expected at least 1, got {max_sessions}")
        per = max_sessions if per_client is None else int(per_client)
        if per < 1:
            raise ValueError(f"per_client: expected at least 1, got {per_client}")
        for name, v in (("ttl_s", ttl_s), ("idle_s", idle_s)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive number of seconds, got {v}")
        self.max_sessions, self.per_client = int(max_sessions), per
        self.ttl_s, self.idle_s, self.clock = float(ttl_s), float(idle_s), clock
        self._entries: dict[str, _Entry] = {}
        self._expired: OrderedDict[str, tuple[str, str]] = OrderedDict()  # id → (why, client)
        self._mutex = threading.Lock()
        self.on_close = on_close

    def _closed(self, session: Any) -> None:
        if self.on_close is not None:
            try:
                self.on_close(session)
            except Exception:  # releasing a session's resources must not fail its request
                log.exception("session %s: releasing it failed", getattr(session, "id", "?"))

    def __len__(self) -> int:
        return len(self._entries)

    def _expiry(self, e: _Entry) -> float:
        return min(e.opened + self.ttl_s, e.used + self.idle_s)

    def _why_expired(self, e: _Entry, now: float) -> str | None:
        if getattr(e.session, "busy", False):
            return None
        if now >= e.opened + self.ttl_s:
            return f"it was open for more than its lifetime of {self.ttl_s:g} s"
        if now >= e.used + self.idle_s:
            return f"it was idle for more than {self.idle_s:g} s"
        return None

    def _expire(self, session_id: str, why: str) -> None:
        e = self._entries.pop(session_id)
        self._expired[session_id] = (why, e.client)
        while len(self._expired) > _EXPIRED_MEMORY:
            self._expired.popitem(last=False)
        log.info("session %s expired: %s", session_id, why)
        self._closed(e.session)

    def _sweep_locked(self, now: float) -> list[str]:
        gone = []
        for sid, e in list(self._entries.items()):
            why = self._why_expired(e, now)
            if why is not None:
                self._expire(sid, why)
                gone.append(sid)
        return gone

    def expire(self, session_ids: set[str] | list[str], why: str) -> None:
        """Close these sessions now (those still open); their ids answer 410 naming ``why``
        (e.g. their worker process stopped)."""
        with self._mutex:
            for sid in session_ids:
                if sid in self._entries:
                    self._expire(sid, why)

    def sweep(self) -> list[str]:
        """Drop every expired session; their ids."""
        with self._mutex:
            return self._sweep_locked(self.clock())

    def _retry_after(self, entries: list[_Entry], now: float) -> int:
        idle = [self._expiry(e) - now for e in entries if not getattr(e.session, "busy", False)]
        return max(1, math.ceil(min(idle))) if idle else RETRY_BACKOFF_S

    def add(self, session: Any, client: str = "") -> None:
        """Open ``session`` for ``client`` (its identity).

        Raises:
            ServiceError: 429 (with a ``Retry-After`` header) when the client or the server
                has no room.
        """
        with self._mutex:
            now = self.clock()
            self._sweep_locked(now)
            mine = [e for e in self._entries.values() if e.client == client]
            if len(mine) >= self.per_client:
                wait = self._retry_after(mine, now)
                raise ServiceError(
                    429,
                    f"too many sessions for this client ({self.per_client} open); DELETE "
                    f"finished ones first or retry in {wait} s",
                    {"Retry-After": str(wait)},
                )
            if len(self._entries) >= self.max_sessions:
                wait = self._retry_after(list(self._entries.values()), now)
                raise ServiceError(
                    429,
                    f"too many sessions ({self.max_sessions} open); DELETE finished ones first "
                    f"or retry in {wait} s",
                    {"Retry-After": str(wait)},
                )
            self._entries[session.id] = _Entry(session, client, now, now)

    def _lookup(self, session_id: str, now: float, client: str | None) -> _Entry:
        e = self._entries.get(session_id)
        if e is not None:
            why = self._why_expired(e, now)
            if why is not None:
                self._expire(session_id, why)
                e = None
        if e is not None and client is not None and e.client != client:
            e = None  # another client's session: answered as if it did not exist
        if e is None:
            why, owner = self._expired.get(session_id, (None, None))
            if why is not None and (client is None or owner == client):
                raise ServiceError(
                    410,
                    f"session {session_id!r} has expired ({why}); create a new one with "
                    "POST /v1/sessions",
                )
            raise ServiceError(
                404,
                f"session {session_id!r} not found (never created, or deleted); create one with "
                "POST /v1/sessions",
            )
        return e

    def get(self, session_id: str, client: str | None = None) -> Any:
        """The session, its idle clock restarted.

        Args:
            session_id: the id.
            client: the asking client's identity (``None``: any; the app always passes it).

        Raises:
            ServiceError: 404 unknown or another client's, 410 expired.
        """
        with self._mutex:
            now = self.clock()
            e = self._lookup(session_id, now, client)
            e.used = now
            return e.session

    def touch(self, session_id: str) -> None:
        """Restart the idle clock of a session still open (after a fit); no-op otherwise."""
        with self._mutex:
            e = self._entries.get(session_id)
            if e is not None:
                e.used = self.clock()

    def remove(self, session_id: str, client: str | None = None) -> Any:
        """Close a session (``client`` as in :meth:`get`).

        Raises:
            ServiceError: 404 unknown or another client's, 410 expired.
        """
        with self._mutex:
            e = self._lookup(session_id, self.clock(), client)
            del self._entries[session_id]
            self._closed(e.session)
            return e.session
