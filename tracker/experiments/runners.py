"""What each kind of batch task does — fit the limits, render a scene, compute its clouds, track —
and which files it reads and writes.

Each runner takes the task's JSON-able ``spec``, the (partial) folder to write into and the RUNS
folder (relative paths in a spec are taken from it), and returns the ``info`` of the task's
``result.json``. The scheduling, retries and publishing are :mod:`armtrack.tracker.experiments.batch`'s.

**Checksums.** :func:`input_checksums` is the SHA-256 of everything a task reads: its spec (the
resolved config, ``config``), and per kind the rig file (render), a scene folder's
``calibration.yaml`` and images (clouds), and for a run also ``scene.yaml``, ``truth.json``,
the clouds and the limits model. A group of files (the images of the task's frames, its clouds)
is one *manifest* digest: the SHA-256 of the sorted ``relative path, file digest`` lines, so
``result.json`` stays small. :func:`output_checksums` lists every file a task wrote.
:func:`check_cached_inputs` refuses a file of another task's folder (a cached scene image, a
cloud, a model) whose bytes differ from what that task recorded: a corrupt cache is an
:class:`armtrack.errors.InputError` naming the file, never silently read.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Callable, Mapping, MutableMapping, Sequence
from pathlib import Path
from typing import Any

from armtrack.errors import InputError
from armtrack.fileio import sha256_file
from armtrack.tracker.experiments.experiment import Task

__all__ = [
    "RECORD_FILES",
    "RUNNERS",
    "check_cached_inputs",
    "input_checksums",
    "input_files",
    "output_checksums",
    "reuse_problem",
    "tasks_to_run",
]

#: Files of a task folder that are the batch's records, not the task's outputs.
RECORD_FILES = ("result.json", "run.log")

#: Digests of files already hashed in this pass (path → hex SHA-256, ``None``: absent).
DigestCache = MutableMapping[Path, str | None]


def _run_limits(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    from armtrack.config import load_config, save_config
    from armtrack.limits.model import LimitsConfig
    from armtrack.limits.synth import SubjectROM, write_synthetic_subject
    from armtrack.limits.workflows import fit_files

    rom = load_config(SubjectROM, spec["subject"])
    cfg = load_config(LimitsConfig, spec["config"])
    subject = write_synthetic_subject(
        out / "subject",
        rom,
        seed=int(spec["seed"]),
        n_frames=int(spec["n_frames"]),
        noise_mm=float(spec["noise_mm"]),
        n_uniform=1000,
        n_band=100,
        n_inverted=50,
        n_valid=100,
    )
    t0 = time.perf_counter()
    model = fit_files([subject / "trials.csv"], config=cfg)
    model.save(out / "model.json")
    save_config(cfg, out / "limits_config.yaml")
    return {"fit_s": time.perf_counter() - t0, "primitives": int(model.blobs.n_primitives)}


def _run_render(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    from armtrack.tracker.stages import render_scene_file
    from armtrack.tracker.synthetic.scene import scene_from_mapping

    upper = spec["scene"].get("kind") == "upper_body"
    if upper:
        from armtrack.tracker.synthetic.upper_scene import upper_scene_from_mapping

        scene = upper_scene_from_mapping(spec["scene"])
    else:
        scene = scene_from_mapping(spec["scene"])
    t0 = time.perf_counter()
    # an upper-body render replaces its whole folder: render beside the task's log, move in
    target = out / ".render" if upper else out
    _, _, result = render_scene_file(
        scene, target, frames=spec["frames"], depth=bool(spec.get("depth", False))
    )
    if upper:
        for p in target.iterdir():
            p.rename(out / p.name)
        target.rmdir()
    return {"render_s": time.perf_counter() - t0, "render_frames": len(result.rendered)}


def _in_runs(path: str, runs: Path) -> Path:
    p = Path(path)
    return p if p.is_absolute() else runs / p


def _run_clouds(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    import numpy as np

    if spec.get("body") == "upper":
        return _run_body_clouds(spec, out, runs)

    from armtrack.config import load_config
    from armtrack.tracker.sensing.stereo import StereoConfig
    from armtrack.tracker.stages import compute_clouds

    cfg = load_config(StereoConfig, spec["stereo"])
    run = compute_clouds(
        _in_runs(spec["scene_dir"], runs),
        out,
        cfg,
        frames=spec["frames"],
        overwrite=True,
        keep_going=False,
        quality=False,
    )
    return {
        "stereo_s": run.total_s,
        "stereo_frames": len(run.written),
        "points_median": float(np.median(run.n_points)) if run.n_points else 0.0,
    }


def _run_body_clouds(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    """Background-removed body clouds of an upper-body experiment's scene."""
    import numpy as np

    from armtrack.config import load_config
    from armtrack.tracker.sensing.segment import SegmentConfig
    from armtrack.tracker.sensing.stereo import StereoConfig
    from armtrack.tracker.stages.upper_track import UpperRunConfig, body_clouds
    from armtrack.tracker.synthetic.scene_dir import SceneDir

    cfg = UpperRunConfig(
        stereo=load_config(StereoConfig, spec["stereo"]["stereo"]),
        segment=load_config(SegmentConfig, spec["stereo"]["segment"]),
    )
    sd = SceneDir(_in_runs(spec["scene_dir"], runs))
    out.mkdir(parents=True, exist_ok=True)
    clouds, secs = body_clouds(sd, sd.rig(), spec["frames"], cfg, write_dir=out)
    n = [len(p) for _, p in clouds]
    return {
        "stereo_s": secs["stereo_s"] + secs["segment_s"],
        "stereo_frames": len(clouds),
        "points_median": float(np.median(n)) if n else 0.0,
    }


def _run_track(spec: Mapping[str, Any], out: Path, runs: Path) -> dict[str, Any]:
    """One (scene, setting) run: the single arm's :func:`track_scene`, or the upper body's
    :func:`track_upper_scene` for ``body: upper`` (its info adds the calibration's seconds)."""
    from armtrack.config import load_config
    from armtrack.tracker.stages import load_limits_model, track_config, track_scene
    from armtrack.tracker.stages.upper_track import UpperRunConfig, track_upper_scene

    upper = spec.get("body") == "upper"
    cfg = load_config(UpperRunConfig, spec["track"]) if upper else track_config(spec["track"])
    if upper:  # the batch's workers fill the cores already: no cloud worker of its own
        cfg = dataclasses.replace(cfg, cloud_workers=0)
    model_path = spec.get("limits_model")
    model = None if model_path is None else load_limits_model(_in_runs(model_path, runs))
    kw: dict[str, Any] = {}
    if upper:
        kw["sizes_cache"] = _sizes_cache(spec, cfg, runs)
        if cfg.prior not in ("given", "none") and model is not None:
            from armtrack.limits.workflows import trial_quaternions

            # the baselines are fitted on the ROM trials the experiment's model was fitted on
            subject = _in_runs(model_path, runs).parent / "subject"  # type: ignore[arg-type]
            kw["prior_quaternions"] = trial_quaternions(model, subject)[0]
    run = (track_upper_scene if upper else track_scene)(
        _in_runs(spec["scene_dir"], runs),
        out,
        cfg,
        model,
        frames=spec["frames"],
        clouds_dir=_in_runs(spec["clouds_dir"], runs),
        limits_path=model_path,
        **kw,
    )
    info = {
        "fit_s": sum(p.fit_time_s for p in run.poses),
        "fit_frames": len(run.poses),
        "has_truth": run.metrics is not None,
    }
    if upper:
        info["calibration_s"] = run.timings_s.get("calibration_s")
    return info


def _sizes_cache(spec: Mapping[str, Any], cfg: Any, runs: Path) -> Path:
    """Where the runs of one scene (its clouds) share their calibrated body sizes:
    ``RUNS/calibrations/<clouds folder>-<hash of the frames, model and settings>.json``."""
    import hashlib
    import json

    from armtrack.config import config_to_dict
    from armtrack.tracker.stages.upper_priors import calibration_config

    # every setting that shapes the calibration; the per-frame priors' switches do not
    with_model = spec.get("limits_model") is not None
    track = config_to_dict(calibration_config(cfg, with_model).track)
    calib = config_to_dict(cfg.calibration)
    doc = json.dumps(
        [spec["clouds_dir"], spec.get("limits_model"), spec["frames"], track, calib],
        sort_keys=True,
    )
    tag = hashlib.sha256(doc.encode()).hexdigest()[:10]
    return runs / "calibrations" / f"{Path(spec['clouds_dir']).name}-{tag}.json"


#: What each task kind runs: ``runner(spec, out folder, RUNS folder) -> info``.
RUNNERS: dict[str, Callable[[Mapping[str, Any], Path, Path], dict[str, Any]]] = {
    "limits": _run_limits,
    "render": _run_render,
    "clouds": _run_clouds,
    "track": _run_track,
}


# ----------------------------------------------------------------------------- checksums


def _digest_of(path: Path, cache: DigestCache | None) -> str | None:
    """SHA-256 of a file (``None`` when it does not exist), memoised in ``cache``."""
    if cache is not None and path in cache:
        return cache[path]
    try:
        d: str | None = sha256_file(path)
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        d = None
    if cache is not None:
        cache[path] = d
    return d


def _frame_files(folder: Path, frames: list[int], suffix: str, per_camera: bool) -> list[Path]:
    names = [f"{int(f):06d}{suffix}" for f in frames]
    if not per_camera:
        return [folder / n for n in names]
    cams = sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []
    return [cam / n for cam in cams for n in names]


def input_files(task: Mapping[str, Any], runs: Path) -> dict[str, tuple[Path, list[Path] | None]]:
    """The files a task reads, by name: ``name → (path, None)`` for one file, ``name → (folder,
    files)`` for a group hashed as one manifest (see the module docstring).

    Names: ``rig`` (render), ``calibration.yaml`` and ``images`` (clouds and runs), and for runs
    ``scene.yaml``, ``truth.json``, ``clouds`` and ``limits model``. The images are those of the
    task's frames in every camera folder; a run's clouds are its frames' ``<frame:06d>.ply``.
    """
    from armtrack.config import ConfigError
    from armtrack.resources import resolve_path

    spec, kind = task["spec"], task["kind"]
    files: dict[str, tuple[Path, list[Path] | None]] = {}
    if kind == "render" and isinstance(spec.get("scene"), Mapping) and spec["scene"].get("rig"):
        rig = str(spec["scene"]["rig"])
        try:
            files["rig"] = (resolve_path(rig, "rig"), None)
        except ConfigError:
            files["rig"] = (Path(rig), None)
    frames = list(spec.get("frames") or [])
    if kind in ("clouds", "track") and spec.get("scene_dir") is not None:
        sd = _in_runs(spec["scene_dir"], runs)
        names = ("scene.yaml", "calibration.yaml", "truth.json") if kind == "track" else ()
        for name in names or ("calibration.yaml",):
            files[name] = (sd / name, None)
        files["images"] = (sd / "images", _frame_files(sd / "images", frames, ".png", True))
    if kind == "track" and spec.get("clouds_dir") is not None:
        clouds = _in_runs(spec["clouds_dir"], runs)
        files["clouds"] = (clouds, _frame_files(clouds, frames, ".ply", False))
    if kind == "track" and spec.get("limits_model") is not None:
        files["limits model"] = (_in_runs(spec["limits_model"], runs), None)
    return files


def input_checksums(
    task: Mapping[str, Any], runs: Path, cache: DigestCache | None = None
) -> dict[str, dict[str, Any]]:
    """``name → {"path", "sha256"[, "files"]}`` of everything the task reads (``sha256``
    ``None``: the file is absent), ``config`` being the task's spec as canonical JSON."""
    spec_json = json.dumps(task["spec"], sort_keys=True, default=str, separators=(",", ":"))
    out: dict[str, dict[str, Any]] = {
        "config": {"path": None, "sha256": hashlib.sha256(spec_json.encode()).hexdigest()}
    }
    for name, (path, group) in input_files(task, runs).items():
        if group is None:
            out[name] = {"path": str(path), "sha256": _digest_of(path, cache)}
            continue
        h = hashlib.sha256()
        for f in group:
            h.update(f"{f.relative_to(path).as_posix()}\t{_digest_of(f, cache) or '-'}\n".encode())
        out[name] = {"path": str(path), "files": len(group), "sha256": h.hexdigest()}
    return out


def output_checksums(folder: Path, cache: DigestCache | None = None) -> dict[str, str]:
    """``relative path → SHA-256`` of every file under a task folder but its records
    (:data:`RECORD_FILES`)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder).as_posix()
        if p.is_file() and rel not in RECORD_FILES:
            d = _digest_of(p, cache)
            if d is not None:
                out[rel] = d
    return out


def check_cached_inputs(
    task: Mapping[str, Any], runs: Path, cache: DigestCache | None = None
) -> None:
    """Refuse to read a file of another task's folder that differs from what that task recorded.

    Raises:
        InputError: a cached scene image, cloud or model that is corrupt, edited or missing,
            naming the file and the task that rebuilds it (the next batch invocation does).
    """
    from armtrack.tracker.experiments.summary import read_result

    recorded: dict[Path, dict[str, str] | None] = {}
    for path, group in input_files(task, runs).values():
        for f in group if group is not None else [path]:
            try:
                rel = f.resolve().relative_to(runs.resolve())
            except ValueError:
                continue  # not in the RUNS folder: a user's file, checked by its own reader
            if len(rel.parts) < 3:
                continue
            owner = runs / rel.parts[0] / rel.parts[1]
            if owner not in recorded:
                r = read_result(owner) or {}
                sums = r.get("checksums") if r.get("status") == "done" else None
                recorded[owner] = sums.get("outputs") if isinstance(sums, dict) else None
            outputs = recorded[owner]
            name = Path(*rel.parts[2:]).as_posix()
            if outputs is None or name not in outputs:
                continue
            now = _digest_of(f, cache)
            if now != outputs[name]:
                what = "is missing" if now is None else "does not match the checksum"
                raise InputError(
                    f"{f}: {what} that task {rel.parts[1]} recorded when it wrote it (a corrupt "
                    f"or edited cache file); run the batch again: it rebuilds "
                    f"{rel.parts[0]}/{rel.parts[1]}"
                )


# ----------------------------------------------------------------------------- reuse


def reuse_problem(
    runs_dir: str | Path,
    task: Task,
    result: Mapping[str, Any],
    cache: DigestCache | None = None,
) -> str | None:
    """Why a finished task must run again, or ``None`` when its result still holds.

    A done task holds while its recorded input checksums match today's files and its output
    files match theirs; a failed one is run again when its failure was ``transient`` or its
    inputs changed since. ``cache`` shares file digests between the tasks of one invocation.
    """
    runs = Path(runs_dir)
    sums = result.get("checksums")
    done = result.get("status") == "done"
    if not done and result.get("transient"):
        return f"its failure was the machine's ({result.get('error')})"
    if not isinstance(sums, dict) or not isinstance(sums.get("inputs"), dict):
        # a failure the batch recorded itself (DependencyFailed) runs again with its dependency
        return "its result.json records no checksums (written by an older armtrack)" * done or None
    since = "since the run" if done else "since it failed"
    then = sums["inputs"]
    now = input_checksums(task.to_dict(), runs, cache)
    for name in sorted(set(then) | set(now), key=lambda n: (n != "config", n)):
        a, b = (then.get(name) or {}).get("sha256"), (now.get(name) or {}).get("sha256")
        if a != b:
            return f"{name} {'appeared' if a is None else 'is gone' if b is None else 'changed'} {since}"
    if not done:
        return None
    outputs = sums.get("outputs")
    if not isinstance(outputs, dict):
        return "its result.json records no output checksums"
    folder = runs / task.out
    have = output_checksums(folder, cache)
    for rel, digest in sorted(outputs.items()):
        if have.get(rel) != digest:
            what = "is missing" if rel not in have else "does not match its checksum"
            return f"{task.out}/{rel} {what} (a corrupt or edited output)"
    return None


def tasks_to_run(
    runs: Path,
    tasks: Sequence[Task],
    found: Mapping[str, Mapping[str, Any] | None],
    only_failed: bool,
) -> tuple[list[Task], list[tuple[str, str]]]:
    """The tasks an invocation runs, in plan order, and the finished ones among them with the
    reason (:func:`reuse_problem`; a task whose dependency runs again runs again too).

    Args:
        runs: the RUNS folder.
        tasks: the plan's tasks (dependencies first).
        found: each task's ``result.json`` (``None``: pending).
        only_failed: run the failed tasks only (and those that use a task run again).
    """
    todo: list[Task] = []
    rerun: list[tuple[str, str]] = []
    chosen: set[str] = set()
    cache: DigestCache = {}
    for t in tasks:  # dependencies come first in a plan
        why: str | None = None
        again = next((d for d in t.deps if d in chosen), None)
        result = found[t.id]
        if result is None:
            run = not only_failed
        elif again is not None:
            run, why = True, f"it uses {again}, which runs again"
        elif only_failed:
            run = result.get("status") == "failed"
        else:
            why = reuse_problem(runs, t, result, cache)
            run = why is not None
        if run:
            todo.append(t)
            chosen.add(t.id)
            if why is not None:
                rerun.append((t.id, why))
    return todo, rerun
