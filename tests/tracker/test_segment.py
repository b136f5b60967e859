"""Background removal (tracker.sensing.segment): planes, working volume, clusters; truth scores only."""

from __future__ import annotations

import numpy as np
import pytest

from armtrack.errors import InputError
from armtrack.resources import config_file
from armtrack.tracker.sensing.cameras import load_rig
from armtrack.tracker.sensing.segment import (
    REASONS,
    SegmentConfig,
    remove_background,
    volume_centre,
    working_volume,
)


@pytest.fixture(scope="module")
def rig():
    return load_rig(config_file("rigs/tiny.yaml"))


def _body(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """A torso-like ellipsoid surface and an arm-like cylinder near the tiny rig's target (mm)."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    torso = d * np.array([180.0, 110.0, 300.0]) + np.array([-150.0, 50.0, -150.0])
    t = rng.uniform(0, 2 * np.pi, n // 3)
    s = rng.uniform(0, 550, n // 3)
    arm = np.stack([200 + 45 * np.cos(t), 100 + 45 * np.sin(t) + 0.3 * s, 50 - s], axis=1)
    return np.concatenate([torso, arm]) + rng.normal(0, 3, (n + n // 3, 3))


def _background(rng: np.random.Generator, noise_mm: float) -> np.ndarray:
    """A noisy back wall (y = -800) and floor (z = -1400), as in the synthetic scenes."""
    wall = np.stack(
        [rng.uniform(-2500, 2500, 6000), np.full(6000, -800.0), rng.uniform(-1400, 1500, 6000)], 1
    )
    floor = np.stack(
        [rng.uniform(-2500, 2500, 3000), rng.uniform(-800, 1500, 3000), np.full(3000, -1400.0)], 1
    )
    bg = np.concatenate([wall, floor])
    bg[:6000, 1] += rng.normal(0, noise_mm, 6000)
    bg[6000:, 2] += rng.normal(0, noise_mm, 3000)
    return bg


def _scores(kept: np.ndarray, body: np.ndarray) -> tuple[float, float]:
    tp = float((kept & body).sum())
    return tp / max(int(kept.sum()), 1), tp / max(int(body.sum()), 1)


def test_centre_is_where_the_tiny_rig_looks(rig) -> None:
    assert np.allclose(volume_centre(rig), [200.0, 200.0, -150.0], atol=1.0)


@pytest.mark.parametrize("noise_mm", [5.0, 60.0])
def test_plane_and_blob(rig, noise_mm: float) -> None:
    rng = np.random.default_rng(1)
    body_pts, bg = _body(rng), _background(rng, noise_mm)
    pts = np.concatenate([body_pts, bg])
    body = np.arange(len(pts)) < len(body_pts)  # truth, for scoring only
    res = remove_background(pts, rig)
    precision, recall = _scores(res.kept, body)
    assert precision >= 0.95 and recall >= 0.90, (precision, recall, res.counts)
    kinds = {p.kind for p in res.planes if p.removed}
    assert kinds == {"wall", "floor"} or kinds == {"wall"}, res.planes
    assert sum(res.counts.values()) == len(pts) and set(res.counts) == set(REASONS)
    assert res.kept.shape == (len(pts),) and res.labels.shape == (len(pts),)


def test_far_clutter_is_removed(rig) -> None:
    rng = np.random.default_rng(2)
    body_pts = _body(rng)
    clutter = rng.normal(0, 40, (200, 3)) + np.array([-1500.0, -300.0, 600.0])  # a far lamp
    behind = rng.normal(0, 40, (200, 3)) + np.array([0.0, -3000.0, 0.0])  # beyond far_mm
    pts = np.concatenate([body_pts, clutter, behind])
    res = remove_background(pts, rig)
    assert res.kept[: len(body_pts)].mean() >= 0.98
    assert not res.kept[len(body_pts) :].any()


def test_no_background_left_intact(rig) -> None:
    rng = np.random.default_rng(3)
    pts = _body(rng)
    res = remove_background(pts, rig)
    assert res.kept.mean() >= 0.99, res.counts
    assert not any(p.removed for p in res.planes)  # the torso's planes are too near the centre


def test_a_flat_side_of_the_body_is_not_a_wall(rig) -> None:
    """A flat vertical patch 300 × 600 mm, 450 mm from the centre on the far side from the
    cameras (as the flank of a body standing off the volume's centre, with an arm hanging along
    it, is in the prior suite's traps) passes the floor/wall guards but spans far less than a
    wall: it is kept (``narrow``), where without the extent guard it and everything behind it
    would go. A real wall (the synthetic one) is still removed."""
    rng = np.random.default_rng(5)
    body_pts = _body(rng)
    centre = volume_centre(rig)
    side = np.stack(
        [
            rng.uniform(centre[0] - 150, centre[0] + 150, 1500),
            np.full(1500, centre[1] - 450.0),
            rng.uniform(centre[2] - 300, centre[2] + 300, 1500),
        ],
        1,
    ) + rng.normal(0, 3, (1500, 3))
    pts = np.concatenate([body_pts, side])
    res = remove_background(pts, rig)
    assert res.kept.mean() >= 0.99, res.counts
    assert any(p.kind == "narrow" for p in res.planes), res.planes
    loose = remove_background(pts, rig, SegmentConfig(min_plane_extent_mm=0.0))
    assert any(p.kind == "wall" and p.removed for p in loose.planes), loose.planes
    assert loose.kept[len(body_pts) :].mean() < 0.05
    walls = remove_background(np.concatenate([pts, _background(rng, 5.0)]), rig)
    assert any(p.kind == "wall" and p.removed for p in walls.planes)
    assert walls.kept[len(body_pts) : len(pts)].mean() >= 0.99


def test_rendered_upper_scene_with_background(rig) -> None:
    from armtrack.tracker.sensing.pointcloud import frame_point_cloud
    from armtrack.tracker.sensing.stereo import StereoConfig
    from armtrack.tracker.synthetic.upper_scene import upper_scene_from_mapping

    scene = upper_scene_from_mapping(
        {"kind": "upper_body", "n_frames": 1, "rig": "configs/rigs/tiny.yaml"}
    )
    views = scene.render_frame(0)
    # A region of interest wide enough to let the wall and the floor into the cloud.
    scfg = StereoConfig(
        roi_min_mm=(-5e3, -5e3, -5e3), roi_max_mm=(5e3, 5e3, 5e3), max_depth_mm=4500.0
    )
    pts = frame_point_cloud({k: v.rgb for k, v in views.items()}, scene.rig, scfg).points
    res = remove_background(pts, scene.rig)
    # Truth for scoring: a point is body / background surface if, in some camera, it lands on a
    # pixel of that label within 200 mm of the rendered depth.
    body = np.zeros(len(pts), bool)
    bg = np.zeros(len(pts), bool)
    for cam in scene.rig.cameras:
        uv, depth = cam.project(pts.astype(np.float64))
        u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        ok = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height) & (depth > 0)
        view = views[cam.name]
        pid = np.zeros(len(pts), int)
        dep = np.zeros(len(pts))
        pid[ok], dep[ok] = view.part_id[v[ok], u[ok]], view.depth_mm[v[ok], u[ok]]
        near = ok & (np.abs(dep - depth) < 200.0)
        body |= near & (pid > 0)
        bg |= near & (pid == 0) & (dep > 0)
    bg &= ~body
    precision, recall = _scores(res.kept, body)
    assert recall >= 0.95, (precision, recall, res.counts)
    assert res.kept[bg].mean() <= 0.02, res.counts  # wall and floor surface points removed
    # What stays beside the body are stereo floaters at its silhouette (in the air, not on the
    # wall): precision is bounded by those, not by the background.
    assert precision >= 0.8, (precision, recall, res.counts)
    assert any(p.kind == "wall" for p in res.planes)
    assert any(p.kind == "near" for p in res.planes)  # the torso front was found and kept


def test_deterministic_for_a_seed(rig) -> None:
    rng = np.random.default_rng(4)
    pts = np.concatenate([_body(rng), _background(rng, 30.0)])
    a = remove_background(pts, rig, SegmentConfig(seed=7))
    b = remove_background(pts, rig, SegmentConfig(seed=7))
    assert np.array_equal(a.kept, b.kept) and np.array_equal(a.labels, b.labels)
    assert a.planes == b.planes


def test_empty_and_nonfinite(rig) -> None:
    res = remove_background(np.zeros((0, 3)), rig)
    assert res.kept.shape == (0,) and res.counts["kept"] == 0 and res.planes == ()
    rng = np.random.default_rng(5)
    pts = _body(rng, 600)
    pts[:10, 1] = np.nan
    pts[10, 0] = np.inf
    res = remove_background(pts, rig)
    assert res.counts["nonfinite"] == 11 and not res.kept[:11].any()
    assert res.kept[11:].mean() >= 0.95
    with pytest.raises(InputError, match=r"shape \(N, 3\)"):
        remove_background(np.zeros((5, 2)), rig)
    with pytest.raises(InputError, match="array of numbers"):
        remove_background([["a", "b", "c"]], rig)


def test_config_checks() -> None:
    with pytest.raises(ValueError, match="near_mm must be below far_mm"):
        SegmentConfig(near_mm=4000.0)
    with pytest.raises(ValueError, match="plane_margin_mm"):
        SegmentConfig(plane_margin_mm=500.0)
    with pytest.raises(ValueError):
        SegmentConfig(cluster_eps_mm=-1.0)
    with pytest.raises(ValueError):
        SegmentConfig(plane_distance_mm=float("nan"))


def test_working_volume(rig) -> None:
    cfg = SegmentConfig()
    pts = np.array([[200.0, 200.0, -150.0], [200.0, 200.0, 5000.0], [200.0, -4000.0, -150.0]])
    assert working_volume(pts, rig, cfg).tolist() == [True, False, False]


@pytest.mark.parametrize("noise_mm", [5.0, 60.0])
def test_fast_paths_match_the_exact_search(rig, noise_mm: float) -> None:
    """The RANSAC draw (``plane_sample``) and the voxel-grid DBSCAN (``cluster_voxel_mm``) keep
    what the exhaustive versions keep, up to a few points at the body's edge."""
    rng = np.random.default_rng(3)
    pts = np.concatenate([_body(rng), _background(rng, noise_mm)])
    exact = remove_background(pts, rig, SegmentConfig(plane_sample=0, cluster_voxel_mm=0.0))
    fast = remove_background(pts, rig, SegmentConfig())
    assert SegmentConfig().plane_sample > 0 and SegmentConfig().cluster_voxel_mm > 0
    assert float((exact.kept != fast.kept).mean()) < 0.005, (exact.counts, fast.counts)
    assert [p.kind for p in exact.planes if p.removed] == [p.kind for p in fast.planes if p.removed]
