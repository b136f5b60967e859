"""The upper-body tracker's data: per frame the stereo cloud of every complete camera pair, with
the background removed (:func:`body_clouds`), one after another or made by a worker thread
ahead of the tracker (:class:`CloudPipeline`). ``cfg`` is an
:class:`armtrack.tracker.stages.upper_track.UpperRunConfig` (its ``stereo`` and ``segment``).
Nothing here reads ground truth.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from armtrack.errors import InputError

__all__ = ["CloudPipeline", "body_clouds", "write_points"]

log = logging.getLogger(__name__)


def _frame_rig(rig: Any, sd: Any, frame: int) -> Any | None:
    """The rig restricted to the pairs whose images exist for ``frame`` (``None``: no pair)."""
    from armtrack.tracker.sensing.cameras import Rig

    pairs = tuple(
        (a, b)
        for a, b in rig.pairs
        if sd.image_path(a, frame).is_file() and sd.image_path(b, frame).is_file()
    )
    if not pairs:
        return None
    if pairs == tuple(rig.pairs):
        return rig
    used = {c for p in pairs for c in p}
    return Rig(tuple(c for c in rig.cameras if c.name in used), pairs)


def _one_cloud(
    sd: Any,
    rig: Any,
    f: int,
    cfg: Any,
    cache_dir: Path | None,
    write_dir: Path | None,
    secs: dict[str, float],
) -> np.ndarray:
    """Frame ``f``'s body cloud ``(N, 3)`` mm: from ``cache_dir`` when there, else stereo and
    background removal (written to ``write_dir`` when given); adds its seconds to ``secs``."""
    from armtrack.tracker.sensing.pointcloud import frame_point_cloud, read_ply
    from armtrack.tracker.sensing.segment import remove_background

    name = f"{f:06d}.ply"
    if cache_dir is not None and (cache_dir / name).is_file():
        return read_ply(str(cache_dir / name))[0]
    frig = _frame_rig(rig, sd, f)
    if frig is None:
        log.warning("frame %d: no stereo pair has both images; no data", f)
        pts = np.zeros((0, 3))
    else:
        if frig is not rig:
            log.warning("frame %d: tracked with pairs %s only", f, list(frig.pairs))
        t0 = time.perf_counter()
        cams = sorted({c for p in frig.pairs for c in p})
        try:
            cloud = frame_point_cloud(sd.read_images(f, cams), frig, cfg.stereo)
        except ValueError as err:
            raise InputError(f"{sd.root}: frame {f}: {err}") from None
        t1 = time.perf_counter()
        seg = remove_background(cloud.points, frig, cfg.segment)
        pts = np.asarray(cloud.points)[seg.kept]
        secs["stereo_s"] += t1 - t0
        secs["segment_s"] += time.perf_counter() - t1
    if write_dir is not None:
        write_points(write_dir / name, pts)
    return pts


def body_clouds(
    sd: Any,
    rig: Any,
    frames: Sequence[int],
    cfg: Any,
    *,
    cache_dir: Path | None = None,
    write_dir: Path | None = None,
    on_frame: Callable[[int], Any] | None = None,
) -> tuple[list[tuple[int, np.ndarray]], dict[str, float]]:
    """Background-removed world clouds ``(frame, (N, 3) mm)`` of ``frames`` (module docstring,
    step 1): read from ``cache_dir/<frame:06d>.ply`` when there, else computed (and written to
    ``write_dir`` when given). Returns the clouds and the seconds spent per step."""
    out: list[tuple[int, np.ndarray]] = []
    secs = {"stereo_s": 0.0, "segment_s": 0.0}
    for f in frames:
        out.append((f, _one_cloud(sd, rig, f, cfg, cache_dir, write_dir, secs)))
        if on_frame is not None:
            on_frame(f)
    return out, secs


class _Collect(logging.Handler):
    """Keeps the worker's log records, to be logged again by the tracker's process."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.records: list[tuple[str, int, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append((record.name, record.levelno, record.getMessage()))


def _cloud_job(
    sd: Any, rig: Any, f: int, cfg: Any, cache_dir: Path | None, write_dir: Path | None
) -> tuple[np.ndarray, dict[str, float], list[tuple[str, int, str]]]:
    """:func:`_one_cloud` for the worker process: the cloud, its seconds and its log records
    (a worker's log would otherwise be lost)."""
    secs = {"stereo_s": 0.0, "segment_s": 0.0}
    handler = _Collect()
    root = logging.getLogger("armtrack")
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        return _one_cloud(sd, rig, f, cfg, cache_dir, write_dir, secs), secs, handler.records
    finally:
        root.removeHandler(handler)


def _warm_worker() -> None:
    """The worker's start: one thread (the tracker has the other core), the stereo modules
    imported before the first frame is asked for."""
    from armtrack.threads import set_threads

    set_threads(1, opencv=True)
    import armtrack.tracker.sensing.pointcloud
    import armtrack.tracker.sensing.segment  # noqa: F401


class CloudPipeline:
    """Body clouds made ahead of the tracker. ``start(frames)`` queues frames in order;
    :meth:`take` and iteration yield ``(frame, points)`` in that order, waiting for each;
    ``close()`` cancels what is left; ``secs`` sums the stereo and segmentation seconds.

    With ``workers=1`` a worker process makes the frames queued with ``start(frames)`` while the
    tracker fits: decoding, stereo and background removal run on a second core (not a thread:
    the fit's many small torch calls hold the GIL). The worker is spawned when the pipeline is made and imports while frames queued
    with ``start(frames, here=True)`` are made in this process (the calibration's frames). A
    script that makes one needs the usual ``if __name__ == "__main__":`` guard (the spawned
    worker imports it; Python says so otherwise). ``workers=0``: every frame in this process.
    """

    def __init__(
        self,
        sd: Any,
        rig: Any,
        cfg: Any,
        cache_dir: Path | None,
        write_dir: Path | None,
        *,
        workers: int = 1,
    ) -> None:
        self._args = (sd, rig, cfg, cache_dir, write_dir)
        self.secs = {"stereo_s": 0.0, "segment_s": 0.0}
        self._pool: Any = None
        if workers > 0:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            ctx = multiprocessing.get_context("spawn")  # fork would copy the fit's threads' locks
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=ctx)
            self._warm = self._pool.submit(_warm_worker)
        self._queue: list[tuple[int, Any]] = []
        self._next = 0

    def wait_ready(self) -> None:
        """Wait until the worker has started (spawned and imported; a few seconds), e.g. to
        time the steady state."""
        if self._pool is not None:
            self._warm.result()

    def start(self, frames: Sequence[int], *, here: bool = False) -> None:
        """Queue ``frames`` (after any queued before): for the worker, or with ``here`` (or
        without a worker) made in this process when taken."""
        for f in frames:
            local = here or self._pool is None
            job = None if local else self._pool.submit(_cloud_job, *self._job(f))
            self._queue.append((f, job))

    def _job(self, f: int) -> tuple[Any, ...]:
        sd, rig, cfg, cache, write = self._args
        return sd, rig, f, cfg, cache, write

    def take(self, n: int) -> list[tuple[int, np.ndarray]]:
        """The next ``n`` clouds (fewer at the end), waiting for them."""
        out = []
        while len(out) < n and self._next < len(self._queue):
            f, job = self._queue[self._next]
            if job is None:
                pts = _one_cloud(*self._job(f), self.secs)
            else:
                pts, secs, records = job.result()
                for k, v in secs.items():
                    self.secs[k] += v
                for name, level, msg in records:
                    logging.getLogger(name).log(level, "%s", msg)
            out.append((f, pts))
            self._next += 1
        return out

    def __iter__(self) -> Any:
        while self._next < len(self._queue):
            yield from self.take(1)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)


def write_points(path: Path, pts: np.ndarray) -> None:
    """A body cloud ``(N, 3)`` mm as a PLY (float32 positions, as stereo makes them)."""
    from armtrack.tracker.sensing.pointcloud import FusedCloud, write_ply

    p = np.asarray(pts, dtype=np.float32).reshape(-1, 3)
    z = np.zeros_like(p)
    write_ply(FusedCloud(p, z, np.zeros(p.shape, np.uint8), {}), str(path))
