"""Experiment files: validation before anything runs, and the plan (tasks, ids, labels)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from armtrack.config import ConfigError
from armtrack.tracker.experiments.experiment import (
    load_experiment,
    parse_frame_range,
    plan_experiment,
)

REPO = Path(__file__).resolve().parents[2]
INVERTED = str(REPO / "sample_scenes" / "inverted_arm")
REACH = str(REPO / "sample_scenes" / "reach" / "scene.yaml")
WAVE = str(REPO / "sample_scenes" / "wave" / "scene.yaml")
TINY_RIG = str(REPO / "configs" / "rigs" / "tiny.yaml")


def _write(tmp_path: Path, doc: dict, name: str = "exp.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return p


def _plan(tmp_path: Path, doc: dict):  # type: ignore[no-untyped-def]
    p = _write(tmp_path, doc)
    return plan_experiment(load_experiment(p), p)


BASE = {
    "name": "t",
    "scenes": [{"dir": INVERTED, "frames": "0:3"}],
    "base_set": {"figures": False},
    "grid": {"fit.prior": ["none", "elbow"]},
}


def test_grid_expands_into_runs_sharing_clouds(tmp_path: Path) -> None:
    plan = _plan(tmp_path, BASE)
    kinds = [t.kind for t in plan.tasks]
    assert kinds.count("track") == 2 and kinds.count("clouds") == 1
    assert kinds.count("render") == 0  # a rendered folder is used in place
    runs = plan.runs
    assert [r.label["setting"] for r in runs] == ["elbow", "none"]
    assert {r.label["fit.prior"] for r in runs} == {"none", "elbow"}
    assert all(r.deps == (plan.tasks[0].id,) for r in runs)
    assert runs[0].spec["frames"] == [0, 1, 2]
    assert plan.override_keys == ("fit.prior",)


def test_ids_are_stable_and_change_with_the_setting(tmp_path: Path) -> None:
    a = {t.id for t in _plan(tmp_path, BASE).runs}
    assert a == {t.id for t in _plan(tmp_path, BASE).runs}
    doc = json.loads(json.dumps(BASE))
    doc["base_set"]["fit.max_iter"] = 7
    b = {t.id for t in _plan(tmp_path, doc).runs}
    assert not (a & b)  # a changed setting is a new run
    doc = json.loads(json.dumps(BASE))
    doc["grid"]["fit.prior"] = ["none", "shoulder"]
    doc["limits"] = {"subject": str(REPO / "configs" / "subjects" / "default.yaml")}
    c = _plan(tmp_path, doc)
    none_id = next(t.id for t in _plan(tmp_path, BASE).runs if t.label["setting"] == "none")
    assert none_id in {t.id for t in c.runs}  # the unchanged run keeps its id (no model used)
    shoulder = next(t for t in c.runs if t.label["setting"] == "shoulder")
    assert c.tasks[0].kind == "limits" and c.tasks[0].id in shoulder.deps


def test_settings_cross_grid_and_stereo_overrides_make_new_clouds(tmp_path: Path) -> None:
    doc = {
        **BASE,
        "settings": [
            {"name": "fine", "set": {}},
            {"name": "coarse", "set": {"stereo.voxel_mm": 12.0}},
        ],
    }
    plan = _plan(tmp_path, doc)
    names = sorted(t.label["setting"] for t in plan.runs)
    assert names == ["coarse_elbow", "coarse_none", "fine_elbow", "fine_none"]
    assert sum(t.kind == "clouds" for t in plan.tasks) == 2


def test_generator_labels_vary_only_with_their_dimension(tmp_path: Path) -> None:
    doc = {
        "name": "g",
        "generate": {
            "motions": [REACH, WAVE],
            "rigs": [TINY_RIG],
            "noise_sigma": [0.5, 2.0],
            "set": {"n_frames": 2},
        },
        "grid": {"fit.prior": ["none"]},
    }
    plan = _plan(tmp_path, doc)
    scenes = sorted({t.label["scene"] for t in plan.runs})
    assert scenes == ["reach_n0.5", "reach_n2", "wave_n0.5", "wave_n2"]
    assert sum(t.kind == "render" for t in plan.tasks) == 4
    assert {t.label["rig"] for t in plan.runs} == {"tiny"}
    assert {t.label["noise_sigma"] for t in plan.runs} == {0.5, 2.0}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"colour": 1}, "unknown key 'colour'"),
        ({"grid": {"fit.prior": []}}, "non-empty list"),
        ({"grid": {}}, "no setting"),
        ({"scenes": []}, "no scene"),
        ({"scenes": [{"dir": "/no/such/scene"}]}, "not found"),
        ({"scenes": [{"file": "nope/scene.yaml"}]}, "not found"),
        ({"scenes": [{"dir": INVERTED, "file": REACH}]}, "exactly one of"),
        ({"scenes": [{"dir": INVERTED, "frames": "50:60"}]}, "selects no frame"),
        ({"scenes": [{"file": REACH, "set": {"n_framez": 2}}]}, "n_framez"),
        ({"grid": {"fit.nope": [1]}}, "nope"),
        ({"grid": {"fit.prior": ["sometimes"]}}, "fit.prior"),
        ({"grid": {"fit.prior": ["both"]}}, "needs a joint-limit model"),
        ({"limits": {"model": "/no/model.json"}}, "not found"),
        ({"settings": [{"name": "a"}, {"name": "a"}], "grid": {}}, "duplicate"),
        ({"scenes": [{"dir": INVERTED}, {"dir": INVERTED}]}, "occur twice"),
        ({"name": "has space"}, "name"),
    ],
)
def test_malformed_experiments_fail_before_anything_runs(
    tmp_path: Path, change: dict, message: str
) -> None:
    doc = {**BASE, **change}
    with pytest.raises(ConfigError, match=message):
        _plan(tmp_path, doc)
    assert not any(p.name != "exp.yaml" for p in tmp_path.iterdir())  # nothing written


def test_corrupt_model_file_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "model.json"
    bad.write_text("{not json", encoding="utf-8")
    doc = {**BASE, "limits": {"model": str(bad)}, "grid": {"fit.prior": ["both"]}}
    with pytest.raises(ConfigError, match=r"limits\.model"):
        _plan(tmp_path, doc)


def test_bad_yaml_names_the_line(tmp_path: Path) -> None:
    p = tmp_path / "exp.yaml"
    p.write_text("name: t\nscenes: [\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_experiment(p)


def test_relative_paths_from_the_experiment_folder(tmp_path: Path) -> None:
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "scene.yaml").write_text(
        (REPO / "sample_scenes" / "reach" / "scene.yaml").read_text()
    )
    doc = {**BASE, "scenes": [{"file": "s/scene.yaml", "set": {"n_frames": 2}}]}
    plan = _plan(tmp_path, doc)
    assert plan.runs[0].label["motion"] == "reach"


def test_parse_frame_range() -> None:
    assert parse_frame_range(None, 4) == range(4)
    assert parse_frame_range("1:", 4) == range(1, 4)
    assert parse_frame_range("2:99", 4, clip=True) == range(2, 4)
    for bad in ("a:b", "1:2:3", "-1:2", "5:9"):
        with pytest.raises(ValueError):
            parse_frame_range(bad, 4)


def test_a_frame_range_past_the_end_is_refused() -> None:
    # regression: `render --frames 50:70` on a 60-frame scene rendered 50–59 without a word
    with pytest.raises(ValueError, match=r"has 60 frame\(s\).*use 50:60"):
        parse_frame_range("50:70", 60)
    assert parse_frame_range("50:60", 60) == range(50, 60)


def test_an_experiment_wide_range_is_cut_to_each_scene_but_a_scene_range_is_not(
    tmp_path: Path,
) -> None:
    doc = {**BASE, "frames": "0:99", "scenes": [{"dir": INVERTED}]}
    plan = _plan(tmp_path, doc)
    assert len(plan.runs[0].spec["frames"]) == 40
    doc = {**BASE, "scenes": [{"dir": INVERTED, "frames": "0:99"}]}
    with pytest.raises(ConfigError, match=r"scenes\[0\]\.frames: '0:99' ends past the scene"):
        _plan(tmp_path, doc)


def test_a_bad_setting_key_is_blamed_on_the_experiment_not_the_base(tmp_path: Path) -> None:
    # regression: the error named configs/track/default.yaml, which is fine
    base = str(REPO / "configs" / "track" / "default.yaml")
    doc = {
        **BASE,
        "base": base,
        "grid": {},
        "settings": [{"name": "typo", "set": {"fit.priorr": 1}}],
    }
    p = _write(tmp_path, doc)
    with pytest.raises(ConfigError) as info:
        plan_experiment(load_experiment(p), p)
    msg = str(info.value)
    assert msg.startswith(str(p)) and "setting 'typo'" in msg and "'fit.priorr'" in msg
    assert "default.yaml" not in msg and len(msg) < 200


def test_bundled_experiment_validates() -> None:
    p = REPO / "configs" / "experiments" / "limits_ablation.yaml"
    plan = plan_experiment(load_experiment(p), p)
    settings = {t.label["setting"] for t in plan.runs}
    assert {"none", "elbow", "shoulder", "both"} <= settings
    assert {t.label["motion"] for t in plan.runs} >= {"inverted_arm", "reach"}


def test_readme_example_is_a_valid_experiment(tmp_path: Path) -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Experiments at scale", 1)[1]
    block = section.split("```yaml\n", 1)[1].split("```", 1)[0]
    p = tmp_path / "readme_example.yaml"
    p.write_text(block, encoding="utf-8")
    plan = plan_experiment(load_experiment(p), REPO / "readme_example.yaml")
    scenes = {t.label["scene"] for t in plan.runs}
    assert {"inverted_arm", "reach", "wave"} <= scenes
    assert len(scenes) == 3 + 2 * 2 * 2  # listed + generated (rigs × noise × seeds)
    assert len({t.label["setting"] for t in plan.runs}) == 2 * 4
