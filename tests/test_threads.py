"""The thread caps and the preloaded fork server of :mod:`armtrack.threads`."""

from __future__ import annotations

import multiprocessing
import os
import sys
from concurrent.futures import ProcessPoolExecutor

import pytest

from armtrack.threads import THREAD_ENV, preloaded_context


def _env_and_modules() -> tuple[dict[str, str | None], bool]:
    return {k: os.environ.get(k) for k in THREAD_ENV}, "colorsys" in sys.modules


@pytest.mark.skipif(
    "forkserver" not in multiprocessing.get_all_start_methods(), reason="no fork server here"
)
def test_preloaded_context_forks_workers_with_the_cap_and_leaves_this_env_alone() -> None:
    from multiprocessing import forkserver

    forkserver._forkserver._stop()  # a fresh fork server, started by the call below
    before = {k: os.environ.get(k) for k in THREAD_ENV}
    ctx, forked = preloaded_context(3, ["colorsys"])
    assert forked and ctx.get_start_method() == "forkserver"
    assert {k: os.environ.get(k) for k in THREAD_ENV} == before  # restored here
    with ProcessPoolExecutor(1, mp_context=ctx) as pool:
        env, preloaded = pool.submit(_env_and_modules).result(timeout=60)
    assert env == dict.fromkeys(THREAD_ENV, "3")  # inherited from the fork server
    assert preloaded  # imported by the fork server before the fork
    forkserver._forkserver._stop()  # later pools start their own


def test_cap_malloc_arenas_respects_the_users_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    import platform

    from armtrack.threads import cap_malloc_arenas

    monkeypatch.setenv("MALLOC_ARENA_MAX", "4")
    assert cap_malloc_arenas(2) is True  # glibc read it at start-up: nothing to change
    monkeypatch.delenv("MALLOC_ARENA_MAX")
    glibc = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"
    assert cap_malloc_arenas(2) is glibc  # mallopt accepted on glibc, unavailable elsewhere
