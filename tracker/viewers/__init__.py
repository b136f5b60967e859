"""Viewers of tracked upper-body runs: an overlay video over the images, a rerun recording.

* :func:`write_overlay` (``armtrack overlay RUN/ [RUN2/] -o fit.mp4``): the fitted body's part
  silhouettes and joint skeleton projected over one camera's images, one panel per run side by
  side (:mod:`armtrack.tracker.viewers.overlay`);
* :func:`write_recording` (``armtrack view RUN/ [RUN2/] -o run.rrd``): cameras, images, body
  clouds, the fitted bodies and the truth's joints on a frame timeline, for the rerun viewer
  (:mod:`armtrack.tracker.viewers.recording`);
* :func:`write_viewers`: both, for a with/without-limits comparison (the demo's inverted arm).

The runs are read by :func:`read_run` (:mod:`armtrack.tracker.viewers.run`).
"""

from __future__ import annotations

from pathlib import Path

from armtrack.tracker.viewers.overlay import write_overlay
from armtrack.tracker.viewers.recording import write_recording
from armtrack.tracker.viewers.run import TrackedRun, read_run

__all__ = ["TrackedRun", "read_run", "write_overlay", "write_recording", "write_viewers"]


def write_viewers(
    run_with: str | Path, run_without: str | Path, out_dir: str | Path, name: str = "inverted_arm"
) -> tuple[Path, Path]:
    """Write ``OUT/<name>.mp4`` (the two runs side by side) and ``OUT/<name>.rrd`` (both runs)
    of a with/without-limits comparison's run folders.

    Returns:
        ``(video, recording)`` paths.

    Raises:
        InputError, ArmtrackError: what :func:`read_run`, :func:`write_overlay` and
            :func:`write_recording` raise.
    """
    runs = [read_run(run_with, label="with limits"), read_run(run_without, label="without limits")]
    out = Path(out_dir)
    return write_overlay(runs, out / f"{name}.mp4"), write_recording(runs, out / f"{name}.rrd")
