"""Batch throughput: one worker vs a local pool vs a local Ray cluster, on the same grid.

The grid: the bundled inverted-arm scene listed twice (two scene labels, frames ``0:F``) × four
settings (``fit.prior`` none / elbow and two robust scales) = 8 short runs, plus the two stereo
tasks they share. Each configuration runs the whole experiment from an empty RUNS folder
(stereo, tracking, summary; no report), every task single-threaded, so the numbers compare the
backends, not the thread pools. Configurations are interleaved over ``--repeat`` rounds and the
best round is kept. The Ray cluster is started before its timing (an existing engine, as a user
would have it); ``ray.init`` is reported separately. The summaries of all configurations are
compared byte for byte. The local pool forks its workers from a fork server that imports the
heavy modules once (``armtrack.threads.preloaded_context``); it is stopped between runs, so each
run pays its start as a batch process does. Worker start-up is timed apart: a fresh pool's first
task (importing what a task imports) with spawned workers, with a fork server started for it,
and with a fork server already running.

Usage::

    python benchmarks/bench_batch.py [--repeat 2] [--frames 40] [--out results/bench_batch.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from armtrack.fileio import atomic_write  # noqa: E402
from armtrack.tracker.experiments.batch import run_batch  # noqa: E402
from armtrack.tracker.experiments.experiment import load_experiment, plan_experiment  # noqa: E402


def experiment(path: Path, frames: int) -> Path:
    import yaml

    scene = str(REPO / "sample_scenes" / "inverted_arm")
    doc = {
        "name": "bench_batch",
        "scenes": [
            {"dir": scene, "frames": f"0:{frames}", "name": "first"},
            {"dir": scene, "frames": f"0:{frames}", "name": "second"},
        ],
        "base_set": {"figures": False},
        "grid": {"fit.prior": ["none", "elbow"], "fit.robust_scale_mm": [20.0, 30.0]},
    }
    path.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return path


def _ready() -> int:
    """A task that needs what a batch task needs (the runners and the tracker's stages)."""
    import armtrack.tracker.experiments.runners
    import armtrack.tracker.stages.upper_track  # noqa: F401

    return os.getpid()


def _stop_fork_server() -> None:
    from multiprocessing import forkserver

    forkserver._forkserver._stop()  # the next pool starts a fresh one, as a new batch process does


def startup_seconds(workers: int) -> dict[str, float]:
    """Seconds from a new pool of ``workers`` to all of its workers' first answers."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from armtrack.threads import preloaded_context
    from armtrack.tracker.experiments.backends import _PRELOAD, init_worker

    out: dict[str, float] = {}
    for name in ("spawn", "fork server, started with the pool", "fork server running"):
        if name == "spawn":
            ctx, forked = multiprocessing.get_context("spawn"), False
        if name.startswith("fork server, started"):
            _stop_fork_server()
        t0 = time.perf_counter()
        if name != "spawn":
            ctx, forked = preloaded_context(1, _PRELOAD)
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=init_worker,
                                 initargs=(1, os.getpid(), forked)) as pool:  # fmt: skip
            pids = {f.result() for f in [pool.submit(_ready) for _ in range(4 * workers)]}
        out[name] = time.perf_counter() - t0
        assert len(pids) >= 1
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--frames", type=int, default=40, help="frames per scene (2 scenes, ≤ 40)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "bench_batch.json")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench_batch_"))
    exp = experiment(tmp / "exp.yaml", args.frames)
    plan = plan_experiment(load_experiment(exp), exp)
    n_runs = len(plan.runs)
    configs = [
        ("local, 1 worker", "local", 1),
        (f"local, {args.workers} workers", "local", args.workers),
    ]
    ray_init_s = None
    if not args.no_ray:
        import ray

        t0 = time.perf_counter()
        ray.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False)
        ray_init_s = time.perf_counter() - t0
        configs.append((f"ray, {args.workers} CPUs", "ray", args.workers))
    best: dict[str, float] = {}
    summaries: dict[str, bytes] = {}
    for r in range(args.repeat):
        for label, backend, workers in configs:
            if backend == "ray" and r > 0:  # run_batch shut the cluster down: start it again
                import ray

                ray.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False)
            runs = tmp / f"runs_{r}_{backend}_{workers}"
            if backend == "local":
                _stop_fork_server()
            t0 = time.perf_counter()
            res = run_batch(plan, runs, backend=backend, workers=workers)
            wall = time.perf_counter() - t0
            assert res.runs_done == n_runs, f"{label}: {res.failures}"
            best[label] = min(best.get(label, float("inf")), wall)
            summaries[label] = (runs / "summary.csv").read_bytes()
            shutil.rmtree(runs)
            print(f"round {r + 1} {label}: {wall:.1f} s", flush=True)
    base = configs[0][0]
    identical = len(set(summaries.values())) == 1
    rows = []
    print(f"\n{n_runs} runs (+2 stereo tasks), {args.frames} frames each, best of {args.repeat}")
    print(f"{'configuration':<22} {'wall s':>8} {'runs/min':>9} {'vs 1 worker':>12}")
    for label, backend, workers in configs:
        w = best[label]
        rows.append(
            {
                "configuration": label,
                "backend": backend,
                "workers": workers,
                "wall_s": w,
                "runs_per_min": 60 * n_runs / w,
                "speedup_vs_one_worker": best[base] / w,
            }
        )
        print(f"{label:<22} {w:>8.1f} {60 * n_runs / w:>9.1f} {best[base] / w:>11.2f}×")
    if ray_init_s is not None:
        local = best[configs[1][0]]
        print(
            f"ray.init {ray_init_s:.1f} s (not in the timings); ray / local pool "
            f"throughput {local / best[configs[2][0]]:.2f}"
        )
    print(f"summaries identical across configurations: {identical}")
    startup = startup_seconds(args.workers)
    for k, v in startup.items():
        print(f"worker start-up, {args.workers} workers to first answers, {k}: {v:.2f} s")
    doc = {
        "benchmark": "bench_batch",
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "runs": n_runs,
        "frames_per_run": args.frames,
        "repeat": args.repeat,
        "ray_init_s": ray_init_s,
        "summaries_identical": identical,
        "worker_startup_s": startup,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(args.out) as f:
        json.dump(doc, f, indent=1)
        f.write("\n")
    print(f"wrote {args.out}")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
