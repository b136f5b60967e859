"""Fitting a frame in a worker thread under a time budget (``--fit-timeout-s``).

:func:`fit_under_budget` holds the session's lock from the frame-number check until the worker
thread is really done (Python cannot stop a thread), answers 504 when the budget runs out, and
:class:`FitBudget` makes sure that a fit that was given up never changes the session.
"""

from __future__ import annotations

import asyncio
import threading
from concurrent.futures import Executor
from typing import Any

from armtrack.tracker.service.parse import ServiceError

__all__ = ["FitBudget", "fit_under_budget"]


class FitBudget:
    """The hand-off between a fit's worker thread and the request waiting for it under a time
    budget: either the fit commits its frame (:meth:`commit`) or the request gives up
    (:meth:`abandon`), never both — so a timed-out frame never changes the session."""

    def __init__(self) -> None:
        self._mutex = threading.Lock()
        self.state = "running"

    def commit(self) -> bool:
        """Called by the fit with its result ready: whether it may keep it."""
        with self._mutex:
            if self.state == "abandoned":
                return False
            self.state = "committed"
            return True

    def abandon(self) -> bool:
        """Called by the request when the budget is spent: whether the fit was stopped from
        committing (``False``: it already committed; take its result)."""
        with self._mutex:
            if self.state == "committed":
                return False
            self.state = "abandoned"
            return True


async def fit_under_budget(
    session: Any,
    store: Any,
    executor: Executor,
    frame: int | None,
    inputs: tuple[Any, Any, Any],
    timeout_s: float | None,
) -> dict[str, Any]:
    """Fit one frame of ``session`` (a :class:`armtrack.tracker.service.sessions.Session`) in
    ``executor``, one frame of a session at a time.

    Args:
        session: the session (its ``lock``, ``next_frame``, ``fit_frame``, ``busy``).
        store: the :class:`armtrack.tracker.service.sessions.SessionStore` (its idle clock
            restarts when the fit ends).
        executor: the fit workers.
        frame: the client's frame number (checked under the lock).
        inputs: ``(points_mm, images, T_world_thorax)`` for ``Session.fit_frame``.
        timeout_s: the budget in seconds (``None``: none).

    Returns:
        ``Session.fit_frame``'s answer.

    Raises:
        ServiceError: 422/409 for the frame number, the fit's own errors, 504 past the budget
            (the session is then unchanged; its lock is released when the thread ends).
    """
    loop = asyncio.get_running_loop()
    await session.lock.acquire()
    try:
        n = session.next_frame(frame)
    except BaseException:
        session.lock.release()
        raise
    session.busy = True
    budget = FitBudget() if timeout_s is not None else None
    future = loop.run_in_executor(executor, session.fit_frame, n, *inputs, budget)

    def fit_ended(f: asyncio.Future[Any]) -> None:  # runs on the event loop, after the thread
        if not f.cancelled():
            f.exception()  # retrieved: a given-up fit's failure is logged by fit_frame
        session.busy = False
        store.touch(session.id)
        session.lock.release()

    future.add_done_callback(fit_ended)
    try:
        return await asyncio.wait_for(asyncio.shield(future), timeout_s)
    except TimeoutError:
        if budget is None or not budget.abandon():  # it committed just now: its answer stands
            return await future
    at = "no frame yet" if session.last_frame is None else f"still at frame {session.last_frame}"
    raise ServiceError(
        504,
        f"frame {n}: the fit ran past its budget of {timeout_s:g} s (armtrack serve "
        f"--fit-timeout-s); the session is unchanged ({at}) and accepts the next frame once "
        "the abandoned fit has stopped",
    )
