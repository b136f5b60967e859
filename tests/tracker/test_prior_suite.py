"""The prior suite: scene families of controlled difficulty, their expansion and the study file.

Nothing here tracks; two tests render two frames each at 160 × 120 (the occlusion, the lost body).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import yaml

from armtrack.config import ConfigError
from armtrack.limits.synth import SyntheticSubject
from armtrack.tracker.experiments.experiment import load_experiment, plan_experiment
from armtrack.tracker.experiments.summary import summary_rows
from armtrack.tracker.synthetic import prior_suite
from armtrack.tracker.synthetic.motion import quaternion_to_swing_twist
from armtrack.tracker.synthetic.prior_suite import (
    FAMILIES,
    TAG_KEYS,
    body_out_of_view,
    suite_scenes,
)
from armtrack.tracker.synthetic.upper_body import forward_kinematics
from armtrack.tracker.synthetic.upper_scene import UpperScene, upper_scene_from_mapping

REPO = Path(__file__).resolve().parents[2]
STUDY = REPO / "configs" / "experiments" / "prior_study.yaml"
#: The families built on the twist trap.
TRAPS = ("trap", "fast", "two_cameras", "sparse", "noisy", "lost")


def _scene(mapping: dict[str, Any], rig: str | None = None) -> UpperScene:
    m = dict(mapping, rig=rig) if rig is not None else mapping
    return upper_scene_from_mapping(m)


def _angle_deg(R0: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Angles (degrees) of ``R0ᵀ R`` for ``R0 (3, 3)``, ``R (F, 3, 3)``."""
    c = (np.einsum("ij,fij->f", R0, R) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


@pytest.mark.parametrize("family", sorted(FAMILIES))
@pytest.mark.parametrize("seed", [0, 1])
def test_every_family_validates_and_stays_inside_the_subject(family: str, seed: int) -> None:
    scene = _scene(FAMILIES[family](seed=seed))
    c = scene.config
    assert 30 <= c.n_frames <= 40 and c.seed == seed
    size = (320, 240) if family == "sparse" else (640, 480)
    assert all((cam.width, cam.height) == size for cam in scene.rig.cameras)
    pose = scene.pose()
    subject = SyntheticSubject()
    for side in ("right", "left"):
        q = torch.as_tensor(pose.shoulder_q[side])
        inside = subject.contains(q)
        assert bool(inside.all()), f"{family} {side}: outside on frames {np.flatnonzero(~inside)}"
        assert (
            pose.elbow_flexion_deg[side].min() >= 0.0 and pose.elbow_flexion_deg[side].max() <= 150
        )
        assert np.abs(pose.pronation_deg[side]).max() <= 90.0


@pytest.mark.parametrize("family", TRAPS)
@pytest.mark.parametrize(("twist", "side"), [(60.0, "right"), (140.0, "left")])
def test_trap_twists_by_its_parameter_with_the_hand_kept(
    family: str, twist: float, side: str
) -> None:
    """While the trapped arm is straight its twist turns by ``straight_twist_deg`` and the hand's
    orientation does not change; then the elbow bends."""
    scene = _scene(FAMILIES[family](straight_twist_deg=twist, side=side, seed=2))
    pose = scene.pose()
    straight = np.flatnonzero(pose.elbow_flexion_deg[side] == 0.0)
    assert len(straight) >= 2 and np.all(np.diff(straight) == 1)
    assert pose.elbow_flexion_deg[side][-1] >= 60.0  # it bends afterwards
    tw = quaternion_to_swing_twist(torch.as_tensor(pose.shoulder_q[side][straight]))[2].numpy()
    assert tw[-1] - tw[0] == pytest.approx(twist, abs=1e-6)
    assert np.all(np.diff(tw) >= -1e-9)
    j = forward_kinematics(pose, scene.body).arm(side)
    hand = _angle_deg(j.R_world_hand[straight[0]], j.R_world_hand[straight])
    upper = _angle_deg(j.R_world_upper[straight[0]], j.R_world_upper[straight])
    assert hand.max() < 1e-4, (
        f"the hand turns by {hand.max():.2g}° at straight frame {hand.argmax()}"
    )
    assert upper[-1] == pytest.approx(twist, abs=1e-4)


def test_twists_beyond_the_subject_are_refused() -> None:
    with pytest.raises(ValueError, match="subject's range"):
        prior_suite.trap(straight_twist_deg=170.0)


@pytest.mark.parametrize("edge", ["external", "internal"])
def test_edge_stays_its_inset_inside_the_twist_limit(edge: str) -> None:
    scene = _scene(prior_suite.edge(inset_deg=4.0, edge=edge, seed=1))
    q = torch.as_tensor(scene.pose().shoulder_q["right"])
    subject = SyntheticSubject()
    el, pl, tw = subject.swing_twist_deg(q)
    lo, hi = subject.twist_limits_deg(el, pl)
    gap = (hi - tw if edge == "external" else tw - lo)[8:]  # after the approach
    assert float((gap - 4.0).abs().max()) < 1e-6
    assert bool(subject.contains(q).all()) and float((el[8:] - el[8]).abs().max()) > 5.0


def test_two_cameras_scene_has_one_stereo_pair() -> None:
    scene = _scene(prior_suite.two_cameras(seed=1))
    assert scene.rig.names == ("cam0", "cam1") and scene.rig.pairs == (("cam0", "cam1"),)
    default = _scene(prior_suite.trap(seed=1)).rig
    for cam in scene.rig.cameras:
        assert np.allclose(cam.K, default[cam.name].K)
        assert np.allclose(cam.T_world_cam, default[cam.name].T_world_cam)


def test_sparse_scene_is_the_default_rig_at_half_resolution() -> None:
    """Same cameras, poses and field of view as the default rig, a quarter of the pixels."""
    scene = _scene(prior_suite.sparse(seed=1))
    default = _scene(prior_suite.trap(seed=1)).rig
    assert scene.rig.names == default.names and scene.rig.pairs == default.pairs
    for cam in scene.rig.cameras:
        ref = default[cam.name]
        assert (cam.width, cam.height) == (ref.width // 2, ref.height // 2)
        assert np.allclose(cam.K[:2, :2], ref.K[:2, :2] / 2)
        assert np.allclose(cam.T_world_cam, ref.T_world_cam)


def test_lost_body_leaves_every_view_for_its_frames() -> None:
    mapping = prior_suite.lost(lost_frames=4, seed=1)
    scene = _scene(mapping)
    out = body_out_of_view(scene)
    gone = np.flatnonzero(out)
    assert len(gone) == 4 and np.all(np.diff(gone) == 1)
    straight = np.flatnonzero(scene.pose().elbow_flexion_deg["right"] == 0.0)
    assert set(gone) < set(straight)  # lost mid-twist, found again still straight
    assert not body_out_of_view(_scene(prior_suite.trap(seed=1))).any()
    tiny = _scene(mapping, rig="configs/rigs/tiny.yaml")
    seen, lost = tiny.render_frame(int(gone[0]) - 1), tiny.render_frame(int(gone[0]))
    assert all((v.part_id > 0).sum() > 500 for v in seen.values())
    assert all((v.part_id > 0).sum() == 0 for v in lost.values())


def test_occluded_forearm_is_hidden_behind_the_back() -> None:
    tiny = _scene(prior_suite.occluded(occlusion="behind", seed=1), rig="configs/rigs/tiny.yaml")
    seen, hidden = (tiny.render_frame(f) for f in (0, 18))

    def arm(views: dict[str, Any]) -> int:  # right forearm and hand pixels, every camera
        return sum(int(np.isin(v.part_id, (3, 4)).sum()) for v in views.values())

    assert arm(hidden) < 0.4 * arm(seen), (arm(seen), arm(hidden))


def test_noisy_and_fast_change_what_they_say() -> None:
    base, noisy = prior_suite.trap(seed=1), prior_suite.noisy(noise_sigma=6.0, seed=1)
    assert (base.get("noise_sigma", 1.0), noisy["noise_sigma"]) == (1.0, 6.0)

    def step_deg(mapping: dict[str, Any]) -> float:
        q = torch.as_tensor(_scene(mapping).pose().shoulder_q["right"])
        d = (q[1:] * q[:-1]).sum(-1).abs().clamp(max=1.0)
        return float(torch.rad2deg(2.0 * torch.acos(d)).max())

    fast = prior_suite.fast(speedup=3.0, seed=1)
    assert step_deg(fast) > 2.5 * step_deg(base)
    assert fast["n_frames"] == 30


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_seeds_give_different_but_reproducible_motions(family: str) -> None:
    a, b = FAMILIES[family](seed=0), FAMILIES[family](seed=0)
    assert a == b
    c = FAMILIES[family](seed=1)
    assert c["right_arm"] != a["right_arm"] or c["thorax"] != a["thorax"]


def test_suite_expands_a_grid_with_stable_names_and_tags() -> None:
    spec = [
        {"family": "trap", "seeds": [0, 1],
         "params": {"elevation_deg": [40, 70], "straight_twist_deg": [60, 120]}},
        {"family": "occluded", "params": {"occlusion": "front"}, "name": "hide"},
    ]  # fmt: skip
    scenes = suite_scenes(copy.deepcopy(spec))
    names = [n for n, _, _ in scenes]
    assert names == [  # the family's parameter order, whatever the spec's; seeds innermost
        "trap_tw60_el40_s0", "trap_tw60_el40_s1", "trap_tw60_el70_s0", "trap_tw60_el70_s1",
        "trap_tw120_el40_s0", "trap_tw120_el40_s1", "trap_tw120_el70_s0", "trap_tw120_el70_s1",
        "hide_front_s0",
    ]  # fmt: skip
    assert all(tuple(t) == TAG_KEYS for _, _, t in scenes)
    name, mapping, tags = scenes[5]
    assert mapping["name"] == name and tags["seed"] == 1 and tags["family"] == "trap"
    assert (tags["straight_twist_deg"], tags["elevation_deg"], tags["plane_deg"]) == (120, 40, 45.0)
    assert (tags["cameras"], tags["occlusion"], tags["speedup"], tags["n_frames"]) == (
        4,
        "none",
        1,
        36,
    )
    assert scenes[-1][2]["occlusion"] == "front" and scenes[-1][2]["straight_twist_deg"] is None
    again = suite_scenes(copy.deepcopy(spec))
    assert [(n, m, t) for n, m, t in again] == scenes


@pytest.mark.parametrize(
    ("entry", "match"),
    [
        ({"family": "spin"}, r"suite\[0\]\.family: expected one of"),
        ({"family": "edge", "params": {"straight_twist_deg": [60]}}, r"edge has no"),
        ({"family": "trap", "params": {"elevation_deg": []}}, r"at least one value"),
        ({"family": "trap", "seeds": [0.5]}, r"seeds: expected a non-empty list of integers"),
        ({"family": "trap", "params": {"straight_twist_deg": 170}}, r"trap_tw170_s0.*range"),
    ],
)
def test_suite_spec_mistakes_name_the_entry(entry: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        suite_scenes([entry])


def _experiment(tmp_path: Path, suite: list[dict[str, Any]], body: str = "upper") -> Path:
    doc = {
        "name": "s",
        "body": body,
        "limits": {"subject": str(REPO / "configs" / "subjects" / "default.yaml")},
        "generate": {"suite": suite, "frames": "0:4"},
        "base_set": {"figures": False},
        "settings": [
            {"name": "on", "set": {}},
            {"name": "off", "set": {"track.fit.use_limits": False}},
        ],
    }
    p = tmp_path / "exp.yaml"
    p.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return p


def test_suite_scenes_plan_with_their_tags_in_the_summary(tmp_path: Path) -> None:
    p = _experiment(
        tmp_path, [{"family": "trap", "seeds": [3], "params": {"straight_twist_deg": [60, 100]}}]
    )
    plan = plan_experiment(load_experiment(p), p)
    assert sorted(t.kind for t in plan.tasks).count("render") == 2 and len(plan.runs) == 4
    render = next(t for t in plan.tasks if t.kind == "render")
    assert render.spec["scene"]["kind"] == "upper_body" and render.spec["frames"] == [0, 1, 2, 3]
    assert plan.override_keys[-len(TAG_KEYS) :] == tuple(f"suite.{k}" for k in TAG_KEYS)
    run = next(r for r in plan.runs if r.label["scene"] == "trap_tw100_s3")
    assert run.label["motion"] == "trap" and run.label["suite.straight_twist_deg"] == 100
    header, rows, _ = summary_rows(plan.tasks, plan.override_keys, tmp_path / "RUNS")
    row = dict(zip(header, next(r for r in rows if r[0] == run.id), strict=True))
    assert (row["suite.family"], row["suite.straight_twist_deg"], row["suite.cameras"]) == (
        "trap",
        "100",
        "4",
    )
    assert row["status"] == "pending"
    again = plan_experiment(load_experiment(p), p)
    assert [t.id for t in again.tasks] == [t.id for t in plan.tasks]  # re-running finds them


def test_suite_mistakes_in_an_experiment_are_config_errors(tmp_path: Path) -> None:
    p = _experiment(tmp_path, [{"family": "trap", "params": {"twist": [60]}}])
    with pytest.raises(ConfigError, match=r"generate\.suite\[0\]\.params: trap has no \['twist'\]"):
        plan_experiment(load_experiment(p), p)
    with pytest.raises(ConfigError, match="body: upper"):
        load_experiment(_experiment(tmp_path, [{"family": "trap"}], body="arm"))


def test_prior_study_loads_and_plans() -> None:
    plan = plan_experiment(load_experiment(STUDY), STUDY)
    kinds = [t.kind for t in plan.tasks]
    assert (kinds.count("limits"), kinds.count("render"), kinds.count("clouds")) == (1, 15, 15)
    assert len(plan.runs) == 105
    settings = {r.label["setting"] for r in plan.runs}
    assert settings == {"guided", "paper", "cone", "box", "nn", "ranges_only", "no_limits"}
    assert {r.label["suite.family"] for r in plan.runs} == set(FAMILIES)
    scenes = {r.label["scene"]: r.label["suite.seed"] for r in plan.runs}
    assert sorted(s for s, seed in scenes.items() if seed == 0) == [
        "ordinary_s0",
        "trap_tw100_el60_s0",
    ]
    priors = {r.label["setting"]: r.spec["track"]["prior"] for r in plan.runs}
    assert priors["guided"] == "given" and priors["ranges_only"] == "none"
    off = [r for r in plan.runs if r.label["setting"] == "no_limits"]
    assert all(not r.spec["track"]["track"]["fit"]["use_limits"] for r in off)
    # the no-limits runs carry the model too: their scene's shared size calibration uses it
    assert all(r.spec["limits_model"] is not None for r in off)
