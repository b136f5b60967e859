"""The headless renderer: depth against analytic intersections, labels, determinism, glued textures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from armtrack.tracker.sensing.cameras import Camera, Rig, load_rig
from armtrack.tracker.synthetic import render as render_mod
from armtrack.tracker.synthetic.render import BackgroundConfig, Primitive, View, render_views

TINY = Path(__file__).resolve().parents[2] / "configs" / "rigs" / "tiny.yaml"
NO_BG = BackgroundConfig(enabled=False)


def _pose(
    R: np.ndarray | None = None, t: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(axis, float).reshape(3, 1) / np.linalg.norm(axis) * angle)[0]


def _cam_rig(
    fx: float = 200.0, dist: tuple[float, ...] | None = (-0.05, 0.02, 0.0, 0.0, 0.0)
) -> Rig:
    cam = Camera.look_at(
        "c", (300.0, 1900.0, 250.0), (0.0, 0.0, 0.0), fx=fx, width=160, height=120, dist=dist
    )
    return Rig((cam,))


def _ray_sphere(o: np.ndarray, d: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    """Ray parameter of the first hit (inf for a miss); d need not be unit."""
    oc = o - c
    a = (d * d).sum(-1)
    b = 2 * (oc * d).sum(-1)
    cc = (oc * oc).sum(-1) - r * r
    disc = b * b - 4 * a * cc
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    return np.where(disc >= 0, t, np.inf)


def test_public_names() -> None:
    for n in ("Primitive", "View", "BackgroundConfig", "render_views"):
        assert n in render_mod.__all__


def test_sphere_depth_and_labels_match_analytic() -> None:
    rig = _cam_rig()
    c, r = np.array([40.0, -30.0, 20.0]), 120.0
    view = render_views(
        [Primitive("s", 4, "sphere", _pose(t=tuple(c)), (r,))], rig, background=NO_BG
    )["c"]
    assert (
        isinstance(view, View)
        and view.depth_mm.dtype == np.float32
        and view.part_id.dtype == np.uint8
    )
    o, d = rig["c"].rays()
    t = _ray_sphere(o.astype(np.float64), d.astype(np.float64), c, r)
    hit = np.isfinite(t)
    both = hit & (view.part_id == 4)
    # labels agree except possibly on the silhouette (tessellation)
    assert (hit != (view.part_id == 4)).sum() <= 0.05 * hit.sum()
    assert np.all(view.depth_mm[view.part_id == 0] == 0)
    err = np.abs(view.depth_mm[both] - t[both])
    # interior pixels: within ~1 mm
    interior = both & (np.abs(view.depth_mm - t) < 50)
    assert both.sum() > 200
    assert np.median(err) < 0.5 and np.percentile(err[interior[both]], 95) < 1.0, (
        f"worst {err.max():.2f} mm"
    )


def test_capsule_hits_lie_on_the_capsule() -> None:
    rig = _cam_rig(dist=None)
    R = _rot(np.array([0.2, 0.3, 1.0]), 0.9)
    start, radius, length = np.array([-150.0, 20.0, -40.0]), 45.0, 300.0
    prim = Primitive(
        "upper_arm", 2, "capsule", _pose(R, tuple(start)), (radius, length), texture_seed=3
    )
    view = render_views([prim], rig, background=NO_BG)["c"]
    m = view.part_id == 2
    assert m.sum() > 150
    o, d = rig["c"].rays()
    p = o[m] + view.depth_mm[m, None] * d[m]
    axis = R[:, 0]
    s = np.clip((p - start) @ axis, 0.0, length)
    dist = np.linalg.norm(p - (start + s[:, None] * axis), axis=1)
    err = np.abs(dist - radius)
    assert np.percentile(err, 99) < 1.0, f"worst |dist − r| {err.max():.2f} mm"


def test_labels_and_occlusion_order() -> None:
    rig = load_rig(TINY)
    near = Primitive("hand", 4, "box", _pose(t=(200.0, 600.0, -150.0)), (80.0, 80.0, 80.0))
    far = Primitive("torso", 1, "ellipsoid", _pose(t=(200.0, 200.0, -150.0)), (200.0, 150.0, 300.0))
    views = render_views([near, far], rig)
    for name, v in views.items():
        ids = set(np.unique(v.part_id).tolist())
        assert ids == {0, 1, 4}, (name, ids)
        # where the hand is seen, it is in front of the torso
        assert v.depth_mm[v.part_id == 4].max() < v.depth_mm[v.part_id == 1].max()
        assert (v.depth_mm > 0).all()  # the wall and floor fill the rest


def test_render_is_deterministic_and_noise_is_seeded() -> None:
    rig = load_rig(TINY)
    prims = [Primitive("s", 3, "sphere", _pose(t=(200.0, 200.0, -150.0)), (150.0,), texture_seed=7)]
    a = render_views(prims, rig, noise_sigma=2.0, blur_sigma=0.7, seed=5, cameras=["cam0", "cam2"])
    b = render_views(prims, rig, noise_sigma=2.0, blur_sigma=0.7, seed=5, cameras=["cam2"])
    c = render_views(prims, rig, noise_sigma=2.0, blur_sigma=0.7, seed=6, cameras=["cam2"])
    assert list(a) == ["cam0", "cam2"]
    assert np.array_equal(a["cam2"].rgb, b["cam2"].rgb)
    assert not np.array_equal(a["cam2"].rgb, c["cam2"].rgb)
    assert np.array_equal(a["cam2"].depth_mm, c["cam2"].depth_mm)


def test_texture_is_glued_to_the_part() -> None:
    """Move a part (a rotation about the light direction keeps Lambertian shading) and compare colours
    at the same surface points: they agree; a texture fixed in the world would not."""
    rig = _cam_rig(fx=400.0, dist=None)
    cam = rig["c"]
    R_b = _rot(render_mod._LIGHT_DIR, 0.6)
    poses = [_pose(t=(0.0, 0.0, 0.0)), _pose(R_b, (60.0, 10.0, 40.0))]
    size = (140.0, 100.0, 80.0)
    views = [
        render_views([Primitive("e", 1, "ellipsoid", T, size, 11)], rig, background=NO_BG)["c"]
        for T in poses
    ]
    o, d = cam.rays()
    m = views[0].part_id == 1
    p_world = o[m] + views[0].depth_mm[m, None] * d[m]
    p_local = p_world @ poses[0][:3, :3]  # pose 0 is identity
    p_b = p_local @ poses[1][:3, :3].T + poses[1][:3, 3]
    uv, z = cam.project(p_b)
    ui, vi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    ok = (ui >= 0) & (ui < 160) & (vi >= 0) & (vi < 120)
    ok[ok] &= np.abs(views[1].depth_mm[vi[ok], ui[ok]] - z[ok]) < 1.0  # visible in pose B
    assert ok.sum() > 500
    col_a = views[0].rgb[m][ok].astype(float)
    col_b = views[1].rgb[vi[ok], ui[ok]].astype(float)
    glued = np.median(np.abs(col_a - col_b))
    # control: the same pixels of pose B's image, i.e. what a texture fixed in the image would give
    unglued = np.median(np.abs(col_a - views[1].rgb[m][ok].astype(float)))
    assert glued < 6.0 and unglued > 2 * glued, (glued, unglued)


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="capsule needs 2"):
        Primitive("x", 2, "capsule", np.eye(4), (10.0,))
    with pytest.raises(ValueError, match="kind"):
        Primitive("x", 2, "cone", np.eye(4), (10.0,))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="rigid"):
        Primitive("x", 2, "sphere", np.diag([2.0, 1, 1, 1]), (10.0,))
    with pytest.raises(ValueError, match="unknown camera"):
        render_views([], load_rig(TINY), cameras=["nope"])


# ---- the fast path (cached background, culled rays) against the plain reference -------------------
def _posed_arm(frame: int) -> list[Primitive]:
    """The body model's primitives (torso, girdle, neck, head, arm, hand) in a pose of a sample scene."""
    from armtrack.tracker.fitting.primitives import body_primitives
    from armtrack.tracker.synthetic.scene import load_scene

    scene = load_scene(
        Path(__file__).resolve().parents[2] / "sample_scenes/inverted_arm/scene.yaml"
    )
    return body_primitives(scene.pose(frame)[0], scene.body)


def _assert_same_views(fast: dict[str, View], ref: dict[str, View]) -> None:
    assert list(fast) == list(ref)
    for cam in ref:
        a, b = fast[cam], ref[cam]
        for what, x, y in (("rgb", a.rgb, b.rgb), ("part_id", a.part_id, b.part_id)):
            bad = np.argwhere(x != y)
            assert bad.size == 0, (
                f"{cam} {what}: {len(bad)} values differ, first at {bad[0].tolist()}"
            )
        err = np.abs(a.depth_mm.astype(np.float64) - b.depth_mm)
        worst = np.unravel_index(np.argmax(err), err.shape)
        assert err.max() <= 1e-3, f"{cam} depth: worst |Δ| {err.max():.3g} mm at {list(worst)}"


@pytest.mark.parametrize("frame", [0, 16])
@pytest.mark.parametrize("background", [True, False], ids=["background", "no_background"])
def test_fast_path_equals_reference_posed_arm(frame: int, background: bool) -> None:
    rig = load_rig(TINY)
    prims = _posed_arm(frame)
    kw = {"background": BackgroundConfig(enabled=background)}
    fast = render_views(prims, rig, **kw)
    _assert_same_views(fast, render_mod._render_views_reference(prims, rig, **kw))
    for v in fast.values():  # the body is there, and covers a small part of the image
        assert 0 < np.count_nonzero(v.part_id) < 0.5 * v.part_id.size


def test_fast_path_equals_reference_with_sensor_model() -> None:
    rig = load_rig(TINY)
    prims = _posed_arm(8)
    kw = {"noise_sigma": 1.5, "blur_sigma": 0.6, "seed": 11, "cameras": ["cam3", "cam1"]}
    _assert_same_views(
        render_views(prims, rig, **kw), render_mod._render_views_reference(prims, rig, **kw)
    )


@pytest.mark.parametrize("background", [True, False], ids=["background", "no_background"])
def test_fast_path_equals_reference_at_the_image_border_and_behind_the_camera(
    background: bool,
) -> None:
    """Primitives partly outside the image, wholly behind a camera, and reaching behind one (then
    every ray is cast), seen also by a camera with strong lens distortion."""
    rig = load_rig(TINY)
    cam0 = rig["cam0"]
    R_c, eye = cam0.T_world_cam[:3, :3], cam0.T_world_cam[:3, 3]
    strong = Camera.look_at(
        "strong",
        tuple(eye),
        (200.0, 200.0, -150.0),
        fx=110.0,
        width=160,
        height=120,
        dist=(-0.3, 0.09, 0.002, -0.001, 0.0),
    )
    rig = Rig((*rig.cameras, strong))
    tilt = _rot(np.array([0.3, -0.5, 0.8]), 1.1)
    edge = eye + 2000.0 * (R_c @ np.array([0.42, -0.1, 1.0]))  # on cam0's right border
    behind = eye - 500.0 * R_c[:, 2]
    prims = [
        *_posed_arm(30),
        Primitive("edge_ball", 3, "sphere", _pose(t=tuple(edge)), (180.0,), texture_seed=5),
        Primitive(
            "edge_box", 2, "box", _pose(tilt, tuple(edge + 400.0 * R_c[:, 1])), (300, 120, 90)
        ),
        Primitive("behind", 4, "ellipsoid", _pose(tilt, tuple(behind)), (90.0, 60.0, 40.0)),
    ]
    kw = {"background": BackgroundConfig(enabled=background)}
    fast = render_views(prims, rig, **kw)
    _assert_same_views(fast, render_mod._render_views_reference(prims, rig, **kw))
    border = fast["cam0"].part_id[:, -1]
    assert np.isin(border, [2, 3]).any(), "nothing is cut by cam0's right border"
    # a part straddling cam0's image plane: every ray is cast for cam0
    near = Primitive("near", 4, "capsule", _pose(R_c, tuple(eye - 50.0 * R_c[:, 0])), (30.0, 100.0))
    assert render_mod._body_pixels([near], cam0, render_mod._cam_cache(cam0)) is None
    fast = render_views([near, *prims], rig, **kw)
    _assert_same_views(fast, render_mod._render_views_reference([near, *prims], rig, **kw))


def test_fast_path_culling_keeps_every_hit() -> None:
    """The rays culled away are exactly rays that miss every primitive (the cull is a superset)."""
    rig = load_rig(TINY)
    prims = _posed_arm(20)
    ref = render_mod._render_views_reference(prims, rig, background=NO_BG)
    for cam in rig.cameras:
        sel = render_mod._body_pixels(prims, cam, render_mod._cam_cache(cam))
        assert sel is not None
        hit = np.flatnonzero(ref[cam.name].part_id.ravel())
        assert np.isin(hit, sel).all(), f"{cam.name}: {np.setdiff1d(hit, sel).size} hits culled"
        assert sel.size < 1.5 * hit.size + 200, (sel.size, hit.size)  # and it is tight


def test_views_do_not_share_the_cached_background() -> None:
    rig = load_rig(TINY)
    prims = _posed_arm(0)
    a = render_views(prims, rig)["cam2"]
    a.rgb[:] = 0
    a.depth_mm[:] = -1
    a.part_id[:] = 9
    b = render_views(prims, rig)["cam2"]
    _assert_same_views(
        {"cam2": b}, render_mod._render_views_reference(prims, rig, cameras=["cam2"])
    )
