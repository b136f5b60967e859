# size: the experiment file format and its planner are one concept (validated while planned).
"""Experiment files: many tracking runs described by one YAML file (``armtrack batch``).

An experiment names the scenes (a list, and/or a generator: motions × rigs × noise levels ×
seeds, and scene families of controlled difficulty, :mod:`armtrack.tracker.experiments.suite`),
the settings to compare (a list of named override sets and/or a grid of dotted keys of
:class:`armtrack.tracker.fitting.sequence.TrackConfig`) and the joint-limit model (a model file, or a synthetic
subject to fit one from). :func:`plan_experiment` validates all of it *before anything runs* —
every scene file loads, every scene folder has its calibration and images, every resolved track
config validates, the model loads — and expands it into :class:`Task` objects:

====== =============================== ===========================================
kind   folder under ``RUNS/``          what it does
====== =============================== ===========================================
limits ``limits/<id>/``                fit the joint-limit model (once per experiment)
render ``scenes/<id>/``                render a scene file (skipped for scene folders)
clouds ``clouds/<id>/``                stereo point clouds of a scene's frames, per stereo config
track  ``runs/<id>/``                  one (scene, setting) pair: poses, metrics
====== =============================== ===========================================

A task's id is a readable label plus a hash of everything that decides its output — the resolved
inputs, the ids of the tasks it depends on and :func:`code_version` — so a changed setting is a
new run and an unchanged one is found done and skipped.

Example (``configs/experiments/limits_ablation.yaml`` is the full one)::

    name: ablation
    limits: {subject: configs/subjects/default.yaml, seed: 0}
    scenes:
      - {dir: sample_scenes/inverted_arm}
      - {file: sample_scenes/reach/scene.yaml, frames: "0:30"}
    base_set: {figures: false}
    grid:
      fit.prior: [none, elbow, shoulder, both]

Relative paths are taken from the experiment file's folder first, then the repository root.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass as pydantic_dataclass

from armtrack.config import STRICT, ConfigError, config_to_dict, load_config
from armtrack.resources import package_dirs, resolve_path
from armtrack.tracker.experiments.suite import TAG_PREFIX, SuiteFamily, suite_entries
from armtrack.tracker.synthetic.frame_range import parse_frame_range

__all__ = [
    "EXPERIMENT_KEYS",
    "ExperimentConfig",
    "LimitsSource",
    "Plan",
    "SceneGrid",
    "SceneSource",
    "Setting",
    "Task",
    "code_version",
    "load_experiment",
    "parse_frame_range",
    "plan_experiment",
]


_NAME = r"^[A-Za-z0-9][A-Za-z0-9_.=+-]*$"

#: Top-level keys of an experiment file (for error messages and docs).
EXPERIMENT_KEYS = (
    "name",
    "description",
    "body",
    "limits",
    "scenes",
    "generate",
    "frames",
    "base",
    "base_set",
    "settings",
    "grid",
)


@pydantic_dataclass(config=STRICT)
class LimitsSource:
    """The joint-limit model every run shares: a model file, or a synthetic subject to fit.

    With ``model`` the file is used as is; otherwise a ``limits`` task writes the synthetic
    subject (``armtrack limits synth``) and fits a model on its trials (``armtrack limits fit``).
    """

    model: str | None = None
    """A model file (``armtrack limits fit``); instead of fitting one."""
    subject: str | None = None
    """SubjectROM YAML (``configs/subjects/*.yaml``); default: the built-in subject."""
    seed: int = 0
    """Seeds the synthetic subject's trials."""
    n_frames: Annotated[int, Field(ge=100)] = 24000
    """Trial frames of the synthetic subject."""
    noise_mm: Annotated[float, Field(ge=0.0)] = 1.5
    """Marker noise of the trials (mm)."""
    set: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Overrides of the fit's :class:`armtrack.limits.model.LimitsConfig`, dotted keys → values."""

    @model_validator(mode="after")
    def _one(self) -> LimitsSource:
        if self.model is not None and (self.subject is not None or self.set):
            raise ValueError("limits: give either 'model' or a subject to fit ('subject', 'set')")
        return self


@pydantic_dataclass(config=STRICT)
class SceneSource:
    """One scene: a rendered scene folder, or a scene file rendered into ``RUNS/scenes/``."""

    dir: str | None = None
    """A scene folder (``armtrack render``), used in place and never written to."""
    file: str | None = None
    """A scene YAML (``sample_scenes/*/scene.yaml``), rendered on demand."""
    set: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Overrides of the scene file (dotted keys of :class:`armtrack.tracker.synthetic.scene.SceneConfig`)."""
    name: Annotated[str, Field(pattern=_NAME)] | None = None
    """Label of the scene in the results (default: the scene's name)."""
    frames: str | None = None
    """Frames ``A:B`` (B exclusive) of this scene; default: the experiment's ``frames``."""

    @model_validator(mode="after")
    def _one(self) -> SceneSource:
        if (self.dir is None) == (self.file is None):
            raise ValueError("each scene needs exactly one of 'dir' (rendered) or 'file' (YAML)")
        if self.dir is not None and self.set:
            raise ValueError("'set' overrides apply to a scene 'file' only, not to a rendered dir")
        return self


@pydantic_dataclass(config=STRICT)
class SceneGrid:
    """Scenes generated as the product motions × rigs × noise levels × seeds, and a suite."""

    motions: list[str] = dataclasses.field(default_factory=list)
    """Scene files whose motions (and everything else) are the starting point."""
    rigs: list[str] = dataclasses.field(default_factory=list)
    """Rig files (``configs/rigs/*.yaml``); empty: each scene's own rig."""
    noise_sigma: list[Annotated[float, Field(ge=0.0)]] = dataclasses.field(default_factory=list)
    """Sensor noise levels (grey levels); empty: each scene's own."""
    seeds: list[int] = dataclasses.field(default_factory=list)
    """Noise seeds; empty: each scene's own."""
    set: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Overrides applied to every generated scene (e.g. ``n_frames: 20``)."""
    frames: str | None = None
    """Frames ``A:B`` of every generated scene; default: the experiment's ``frames``."""
    suite: list[SuiteFamily] = dataclasses.field(default_factory=list)
    """Upper-body scene families (:mod:`armtrack.tracker.experiments.suite`), each a grid of its
    parameters × its seeds; ``set`` and ``frames`` apply to them, ``rigs``, ``noise_sigma`` and
    ``seeds`` do not (the families choose their own)."""


@pydantic_dataclass(config=STRICT)
class Setting:
    """A named set of tracking overrides (dotted keys of :class:`armtrack.tracker.fitting.sequence.TrackConfig`)."""

    name: Annotated[str, Field(pattern=_NAME)]
    """Label of the setting in the results."""
    set: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Overrides, e.g. ``{fit.prior: none}``."""


@pydantic_dataclass(config=STRICT)
class ExperimentConfig:
    """An experiment file (see the module docstring)."""

    name: Annotated[str, Field(pattern=_NAME)]
    """Short name (used in the report)."""
    description: str = ""
    """What the experiment is for."""
    body: Literal["arm", "upper"] = "arm"
    """The tracker: ``arm`` (settings are dotted keys of
    :class:`armtrack.tracker.fitting.sequence.TrackConfig`, clouds by ``armtrack stereo``) or
    ``upper`` (thorax and both arms from images alone: dotted keys of
    :class:`armtrack.tracker.stages.upper_track.UpperRunConfig`, base
    ``configs/track/upper.yaml``; clouds are background-removed body clouds)."""
    limits: LimitsSource | None = None
    """The joint-limit model; needed when a setting uses the shoulder prior or the clamp."""
    scenes: list[SceneSource] = dataclasses.field(default_factory=list)
    """Scenes listed one by one."""
    generate: SceneGrid | None = None
    """Scenes generated as a product (added after ``scenes``)."""
    frames: str | None = None
    """Frames ``A:B`` (B exclusive) of every scene unless a scene says otherwise."""
    base: str | None = None
    """Base tracking config YAML (``configs/track/*.yaml``); default: the built-in defaults
    (``configs/track/upper.yaml`` for ``body: upper``)."""
    base_set: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Overrides applied to every run before the setting's own (e.g. ``figures: false``)."""
    settings: list[Setting] = dataclasses.field(default_factory=list)
    """Settings listed one by one."""
    grid: dict[str, list[Any]] = dataclasses.field(default_factory=dict)
    """A grid of overrides, dotted key → values; its product is crossed with ``settings``."""

    @model_validator(mode="after")
    def _nonempty(self) -> ExperimentConfig:
        g = self.generate
        if not self.scenes and (g is None or not (g.motions or g.suite)):
            raise ValueError(
                "no scene: list 'scenes' or give 'generate.motions' or 'generate.suite'"
            )
        if g is not None and g.suite and self.body != "upper":
            raise ValueError("generate.suite makes upper-body scenes: add 'body: upper'")
        if not self.settings and not self.grid:
            raise ValueError("no setting: give 'settings' (a list) or a 'grid' of overrides")
        for key, values in self.grid.items():
            if not isinstance(values, list) or not values:
                raise ValueError(f"grid.{key}: expected a non-empty list of values")
        names = [s.name for s in self.settings]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"settings: duplicate names {dup}; give each setting its own name")
        return self


@dataclasses.dataclass(frozen=True)
class Task:
    """One unit of work: its kind, its folder, the tasks it needs and its JSON-able inputs.

    ``out`` is relative to the RUNS folder; ``label`` holds the columns of its summary row
    (scene, motion, rig, noise, seed, setting, the override values and a suite scene's
    ``suite.*`` tags) for ``track`` tasks.
    """

    kind: Literal["limits", "render", "clouds", "track"]
    id: str
    out: str
    deps: tuple[str, ...]
    spec: dict[str, Any]
    label: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Task:
        return cls(
            kind=d["kind"],
            id=d["id"],
            out=d["out"],
            deps=tuple(d["deps"]),
            spec=dict(d["spec"]),
            label=dict(d["label"]),
        )


@dataclasses.dataclass(frozen=True)
class Plan:
    """The expanded experiment: every task in dependency order, and the summary's columns."""

    experiment: ExperimentConfig
    source: Path | None
    tasks: tuple[Task, ...]
    override_keys: tuple[str, ...]
    code_version: str

    @property
    def runs(self) -> tuple[Task, ...]:
        """The ``track`` tasks (one per (scene, setting) pair), sorted by id."""
        return tuple(sorted((t for t in self.tasks if t.kind == "track"), key=lambda t: t.id))

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": "armtrack-batch-plan",
            "version": 1,
            "experiment": config_to_dict(self.experiment),
            "source": None if self.source is None else str(self.source),
            "code_version": self.code_version,
            "override_keys": list(self.override_keys),
            "tasks": [t.to_dict() for t in self.tasks],
        }


@functools.cache
def code_version() -> str:
    """``<package version>+<12 hex digits>``: a hash of every ``.py`` file of limits/ and tracker/.

    Part of every task id, so results computed by other code are never mistaken for current ones.
    """
    from armtrack.limits import __version__

    h = hashlib.sha256()
    for pkg, folder in package_dirs().items():
        for p in sorted(folder.rglob("*.py")):
            h.update(f"{pkg}/{p.relative_to(folder).as_posix()}".encode())
            h.update(p.read_bytes())
    return f"{__version__}+{h.hexdigest()[:12]}"


def _digest(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:10]


def load_experiment(path: str | Path) -> ExperimentConfig:
    """Read and validate an experiment file (structure only; :func:`plan_experiment` checks the
    scenes, configs and model it names).

    Raises:
        ConfigError: missing file, invalid YAML, unknown keys, an empty grid or scene list.
    """
    return load_config(ExperimentConfig, Path(path))


def _resolve(path: str, what: str, source: Path | None, *, folder: bool = False) -> Path:
    bases = [source.parent] if source is not None else []
    return resolve_path(path, what, bases, folder=folder)


def _as_overrides(values: Mapping[str, Any]) -> list[str]:
    """Dotted key → value mapping as ``KEY=VALUE`` strings (values as JSON, which YAML reads)."""
    return [f"{k}={json.dumps(v)}" for k, v in values.items()]


def _fmt_value(v: Any) -> str:
    return json.dumps(v) if isinstance(v, list | dict) else str(v)


def _settings(exp: ExperimentConfig) -> list[tuple[str, dict[str, Any]]]:
    """(name, overrides) of every setting: each listed one × each grid point."""
    listed = [(s.name, dict(s.set)) for s in exp.settings] or [("", {})]
    keys = list(exp.grid)
    points: list[tuple[str, dict[str, Any]]] = [("", {})]
    if keys:
        points = []
        for combo in itertools.product(*(exp.grid[k] for k in keys)):
            if len(keys) == 1:
                label = _fmt_value(combo[0])
            else:
                label = ",".join(
                    f"{k.split('.')[-1]}={_fmt_value(v)}" for k, v in zip(keys, combo, strict=True)
                )
            points.append((label, dict(zip(keys, combo, strict=True))))
    out = []
    for (sname, sset), (gname, gset) in itertools.product(listed, points):
        name = "_".join(n for n in (sname, gname) if n)
        out.append((re.sub(r"[^A-Za-z0-9_.=+,-]", "-", name), {**sset, **gset}))
    names = [n for n, _ in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"settings: the names {dup} occur twice; rename the settings")
    return out


@dataclasses.dataclass
class _SceneEntry:
    label: str
    motion: str
    rig: str
    noise_sigma: float | None
    seed: int | None
    scene_dir: str  # relative to RUNS for rendered scenes, absolute for given folders
    identity: str
    frames: list[int]
    render: Task | None
    cameras: tuple[str, ...]
    tags: dict[str, Any] = dataclasses.field(default_factory=dict)  # suite scenes' summary columns


def _scene_entries(exp: ExperimentConfig, source: Path | None) -> list[_SceneEntry]:
    from armtrack.tracker.synthetic.scene import load_scene
    from armtrack.tracker.synthetic.scene_dir import SceneDir, SceneDirError
    from armtrack.tracker.synthetic.upper_scene import (
        is_upper_scene_file,
        load_upper_scene,
        upper_scene_from_mapping,
    )

    entries: list[_SceneEntry] = []
    code = code_version()

    def from_file(path: Path, overrides: list[str], label: str | None, frames: str | None) -> None:
        where = f"scene {path}"
        try:
            load = load_upper_scene if is_upper_scene_file(path) else load_scene
            scene = load(path, overrides, strict=True)
        except ConfigError as err:
            raise ConfigError(f"{where}: {err}") from None
        add(scene, where, label, frames)

    def add(
        scene: Any,
        where: str,
        label: str | None,
        frames: str | None,
        motion: str | None = None,
        tags: Mapping[str, Any] | None = None,
    ) -> None:
        cfg = scene.config
        try:
            fr = list(parse_frame_range(frames or exp.frames, cfg.n_frames, clip=frames is None))
        except ValueError as err:
            raise ConfigError(f"{where}: frames: {err}") from None
        name = label or cfg.name
        rid = f"{name}-{_digest(scene.fingerprint(), fr, code)}"
        task = Task(
            kind="render",
            id=rid,
            out=f"scenes/{rid}",
            deps=(),
            spec={"scene": scene.resolved_dict(), "frames": fr, "depth": False},
            label={"scene": name},
        )
        entries.append(
            _SceneEntry(
                label=name,
                motion=motion or cfg.name,
                rig=Path(scene.rig_path).stem,
                noise_sigma=cfg.noise_sigma,
                seed=cfg.seed,
                scene_dir=task.out,
                identity=rid,
                frames=fr,
                render=task,
                cameras=scene.rig.names,
                tags={f"{TAG_PREFIX}{k}": v for k, v in (tags or {}).items()},
            )
        )

    for i, s in enumerate(exp.scenes):
        if s.file is not None:
            path = _resolve(s.file, f"scenes[{i}].file", source)
            from_file(path, _as_overrides(s.set), s.name, s.frames)
            continue
        root = _resolve(s.dir or "", f"scenes[{i}].dir", source, folder=True)
        sd = SceneDir(root)
        try:
            rig = sd.rig()
        except SceneDirError as err:
            raise ConfigError(f"scenes[{i}].dir: {err}") from None
        available = sd.frames(rig.names[0])
        if not available:
            raise ConfigError(
                f"scenes[{i}].dir: {root} has no images under images/{rig.names[0]}/; render it "
                "first (armtrack render) or list its scene file as 'file:'"
            )
        try:
            wanted = parse_frame_range(
                s.frames or exp.frames, max(available) + 1, clip=s.frames is None
            )
        except ValueError as err:
            raise ConfigError(f"scenes[{i}].frames: {err}") from None
        fr = [f for f in wanted if f in set(available)]
        motion, rig_name, noise, seed = root.name, "calibration", None, None
        if sd.scene_yaml.is_file():
            try:
                load_dir = load_upper_scene if is_upper_scene_file(sd.scene_yaml) else load_scene
                scene = load_dir(sd.scene_yaml)
                motion, rig_name = scene.config.name, Path(scene.rig_path).stem
                noise, seed = scene.config.noise_sigma, scene.config.seed
            except ConfigError:
                pass
        content = hashlib.sha256()
        for f in (sd.calibration_yaml, sd.truth_json):
            if f.is_file():
                content.update(f.read_bytes())
        entries.append(
            _SceneEntry(
                label=s.name or motion,
                motion=motion,
                rig=rig_name,
                noise_sigma=noise,
                seed=seed,
                scene_dir=str(root),
                identity=f"{s.name or motion}-{_digest(content.hexdigest(), str(root), fr)}",
                frames=fr,
                render=None,
                cameras=rig.names,
            )
        )
    g = exp.generate
    if g is not None and g.motions:
        motions = [_resolve(m, "generate.motions", source) for m in g.motions]
        rigs = [_resolve(r, "generate.rigs", source) for r in g.rigs] or [None]
        noises = list(g.noise_sigma) or [None]
        seeds = list(g.seeds) or [None]
        for m, r, n, sd_ in itertools.product(motions, rigs, noises, seeds):
            over = _as_overrides(g.set)
            suffix = []
            if r is not None:
                over.append(f"rig={json.dumps(str(r))}")
                if len(rigs) > 1:
                    suffix.append(r.stem)
            if n is not None:
                over.append(f"noise_sigma={n}")
                if len(noises) > 1:
                    suffix.append(f"n{n:g}")
            if sd_ is not None:
                over.append(f"seed={sd_}")
                if len(seeds) > 1:
                    suffix.append(f"s{sd_}")
            from_file(m, over, "_".join([_scene_name(m), *suffix]), g.frames)
    for name, mapping, tags in suite_entries(g.suite) if g is not None else ():
        where = f"generate.suite: scene {name}"
        try:
            scene = upper_scene_from_mapping(mapping, _as_overrides(g.set if g else {}))
        except ConfigError as err:
            raise ConfigError(f"{where}: {err}") from None
        add(scene, where, name, g.frames if g else None, tags["family"], tags)
    labels = [e.label for e in entries]
    dup = sorted({n for n in labels if labels.count(n) > 1})
    if dup:
        raise ConfigError(
            f"scenes: the labels {dup} occur twice; give the scenes distinct 'name:' labels"
        )
    return entries


def _scene_name(path: Path) -> str:
    """The ``name:`` of a scene file (its folder's name when it has none)."""
    import yaml

    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"{path}: {err}") from None
    name = data.get("name") if isinstance(data, dict) else None
    return str(name) if name else path.parent.name


def _limits_task(exp: ExperimentConfig, source: Path | None) -> tuple[Task | None, str | None]:
    """The limits task (or ``None`` for a given model file) and the model's path."""
    from armtrack.limits.model import LimitsConfig
    from armtrack.limits.synth import SubjectROM
    from armtrack.tracker.stages.models import load_limits_model

    src = exp.limits
    if src is None:
        return None, None
    if src.model is not None:
        path = _resolve(src.model, "limits.model", source)
        try:
            load_limits_model(path)  # also refuses a model of another joint, side or frame
        except (OSError, ValueError) as err:
            raise ConfigError(f"limits.model: {err}") from None
        return None, str(path)
    rom = (
        load_config(SubjectROM, _resolve(src.subject, "limits.subject", source))
        if src.subject is not None
        else SubjectROM()
    )
    try:
        cfg = load_config(LimitsConfig, {}, _as_overrides(src.set))
    except ConfigError as err:
        raise ConfigError(f"limits.set: {err}") from None
    spec = {
        "subject": config_to_dict(rom),
        "seed": src.seed,
        "n_frames": src.n_frames,
        "noise_mm": src.noise_mm,
        "config": config_to_dict(cfg),
    }
    tid = f"{rom.name}-{_digest(spec, code_version())}"
    task = Task(kind="limits", id=tid, out=f"limits/{tid}", deps=(), spec=spec, label={})
    return task, f"{task.out}/model.json"


def plan_experiment(exp: ExperimentConfig, source: str | Path | None = None) -> Plan:
    """Validate everything an experiment names and expand it into tasks (module docstring).

    Args:
        exp: the experiment (:func:`load_experiment`).
        source: the experiment file (relative paths are tried from its folder first).

    Raises:
        ConfigError: a scene file or folder that does not exist or does not load, frames that
            select nothing, a setting whose resolved track config is invalid, a model file that
            does not load, or a prior that needs a model when the experiment has none — one
            message naming the part of the experiment and the fix.
    """
    from armtrack.tracker.fitting.sequence import TrackConfig
    from armtrack.tracker.stages.upper_track import UpperRunConfig, load_upper_run_config

    upper = exp.body == "upper"
    config_type: Any = UpperRunConfig if upper else TrackConfig
    src = Path(source).resolve() if source is not None else None
    code = code_version()
    limits_task, model_path = _limits_task(exp, src)
    scenes = _scene_entries(exp, src)
    base = _resolve(exp.base, "base", src) if exp.base is not None else None
    settings = _settings(exp)
    tasks: list[Task] = []
    if limits_task is not None:
        tasks.append(limits_task)
    tasks.extend(e.render for e in scenes if e.render is not None)
    override_keys = sorted({k for _, s in settings for k in s})
    override_keys += list(dict.fromkeys(k for e in scenes for k in e.tags))  # the suite's tags
    clouds: dict[str, Task] = {}
    runs: list[Task] = []
    # each setting resolved once (the same for every scene): name, overrides, config, stereo, prior
    resolved: list[tuple[str, dict[str, Any], dict[str, Any], Any, bool]] = []
    try:  # the base file's own mistakes are its own
        base_cfg = load_upper_run_config(base) if upper else load_config(TrackConfig, base)
        base_data = config_to_dict(base_cfg)
    except ConfigError as err:
        raise ConfigError(f"base: {err}") from None
    exp_file = str(source) if source is not None else "experiment"
    for name, over in settings:
        where = f"setting {name!r}" if name else "base_set"
        try:
            cfg = load_config(
                config_type, base_data, _as_overrides(exp.base_set) + _as_overrides(over)
            )
        except ConfigError as err:  # an override's mistake: blame the experiment, not the base
            msg = str(err).removeprefix("config: ")
            raise ConfigError(f"{exp_file}: {where} (base_set + its overrides): {msg}") from None
        needs = cfg.track.fit.use_limits if upper else cfg.fit.prior.uses_shoulder
        if needs and model_path is None:
            what = "track.fit.use_limits=true" if upper else f"fit.prior={cfg.fit.prior}"
            raise ConfigError(
                f"{where}: {what} needs a joint-limit model; add "
                "'limits: {model: MODEL.json}' or 'limits: {subject: ...}' to the experiment"
            )
        if upper and model_path is not None:
            needs = True  # every setting's sizes are calibrated with the model (shared per scene)
        track = config_to_dict(cfg)
        # what decides a scene's clouds: the stereo settings (and, for the upper body, the
        # background removal that makes them body clouds)
        stereo = (
            {"stereo": track["stereo"], "segment": track["segment"]} if upper else track["stereo"]
        )
        resolved.append((name, over, track, stereo, needs))
    for e in scenes:
        for name, over, track, stereo, needs_model in resolved:
            cid = f"{e.label}-{_digest(e.identity, e.frames, stereo, code)}"
            if cid not in clouds:
                clouds[cid] = Task(
                    kind="clouds",
                    id=cid,
                    out=f"clouds/{cid}",
                    deps=(e.render.id,) if e.render is not None else (),
                    spec={
                        "scene_dir": e.scene_dir,
                        "frames": e.frames,
                        "stereo": stereo,
                        **({"body": "upper"} if upper else {}),
                    },
                    label={"scene": e.label},
                )
            deps = [cid]
            if needs_model and limits_task is not None:
                deps.append(limits_task.id)
            limits_id = (
                (limits_task.id if limits_task is not None else model_path) if needs_model else None
            )
            rid = f"{e.label}__{name or 'base'}__{_digest(cid, track, limits_id, code)}"
            label = {
                "scene": e.label,
                "motion": e.motion,
                "rig": e.rig,
                "noise_sigma": e.noise_sigma,
                "seed": e.seed,
                "setting": name or "base",
                **{k: over.get(k, _get_dotted(track, k)) for k in override_keys},
                **e.tags,
            }
            runs.append(
                Task(
                    kind="track",
                    id=rid,
                    out=f"runs/{rid}",
                    deps=tuple(deps),
                    spec={
                        "scene_dir": e.scene_dir,
                        "clouds_dir": f"clouds/{cid}",
                        "frames": e.frames,
                        "track": track,
                        "limits_model": model_path if needs_model else None,
                        **({"body": "upper"} if upper else {}),
                    },
                    label=label,
                )
            )
    tasks.extend(clouds.values())
    tasks.extend(sorted(runs, key=lambda t: t.id))
    return Plan(
        experiment=exp,
        source=src,
        tasks=tuple(tasks),
        override_keys=tuple(override_keys),
        code_version=code,
    )


def _get_dotted(d: Mapping[str, Any], key: str) -> Any:
    node: Any = d
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node
