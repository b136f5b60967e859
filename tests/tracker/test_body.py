"""The body config (strict YAML) and the primitives handed to the renderer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from armtrack.config import ConfigError
from armtrack.limits.frames import REST_ROTATION
from armtrack.tracker.fitting.body import PART_IDS, ArmBody, load_body
from armtrack.tracker.fitting.kinematics import forward_kinematics_matrix
from armtrack.tracker.fitting.primitives import body_primitives

from .conftest import random_rigid


def test_default_yaml_matches_defaults(repo) -> None:
    assert load_body(repo / "configs" / "body" / "default.yaml") == ArmBody()


def test_unknown_key_names_file_and_key(tmp_path) -> None:
    f = tmp_path / "b.yaml"
    f.write_text("upper_arm:\n  lenght_mm: 310\n")
    with pytest.raises(ConfigError, match=r"b\.yaml.*upper_arm\.lenght_mm"):
        load_body(f)


@pytest.mark.parametrize(
    "override", ["upper_arm.radius_mm=-5", "forearm.length_mm=0", "hand.semi_axes_mm=[1,-1,1]"]
)
def test_non_positive_sizes_are_refused(override: str) -> None:
    with pytest.raises(ConfigError, match=override.split("=")[0].replace(".", r"\.")):
        load_body(None, (override,))


def test_partial_override_keeps_segment_defaults() -> None:
    b = load_body({"forearm": {"radius_mm": 30}})
    assert (b.forearm.length_mm, b.forearm.radius_mm) == (260.0, 30.0)
    assert load_body({"head": None}).head is None


@pytest.fixture
def posed(body):
    T = random_rigid(generator=torch.Generator().manual_seed(0))
    R = REST_ROTATION
    return forward_kinematics_matrix(R, torch.tensor(math.pi / 3, dtype=torch.float64), body, T)


def test_primitives_follow_the_pose(body, posed) -> None:
    pytest.importorskip("armtrack.tracker.synthetic.render")
    prims = {p.name: p for p in body_primitives(posed, body)}
    assert {p.part_id for p in prims.values()} == {
        PART_IDS[k] for k in ("torso", "upper_arm", "forearm", "hand")
    }
    up, fore, hand = prims["upper_arm"], prims["forearm"], prims["hand"]
    assert up.kind == fore.kind == "capsule" and hand.kind == "ellipsoid"
    np.testing.assert_allclose(up.T_world_prim[:3, 3], posed.shoulder_mm.numpy(), atol=1e-9)
    # A capsule's local +x, scaled by its length, ends at the next joint.
    np.testing.assert_allclose(
        up.T_world_prim[:3, :3] @ [up.size[1], 0, 0] + up.T_world_prim[:3, 3],
        posed.elbow_mm.numpy(),
        atol=1e-9,
    )
    np.testing.assert_allclose(
        fore.T_world_prim[:3, :3] @ [fore.size[1], 0, 0] + fore.T_world_prim[:3, 3],
        posed.wrist_mm.numpy(),
        atol=1e-9,
    )
    np.testing.assert_allclose(hand.T_world_prim[:3, 3], posed.hand_mm.numpy(), atol=1e-9)
    assert up.size == (body.upper_arm.radius_mm, body.upper_arm.length_mm)
    for p in prims.values():
        R = p.T_world_prim[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) > 0
    assert len({p.texture_seed for p in prims.values()}) == len(prims)


def test_primitives_without_head(body, posed) -> None:
    pytest.importorskip("armtrack.tracker.synthetic.render")
    headless = load_body({"head": None})
    names = [p.name for p in body_primitives(posed, headless)]
    assert "head" not in names and "neck" not in names and "torso" in names


def test_primitives_need_an_unbatched_pose(body) -> None:
    pose = forward_kinematics_matrix(
        REST_ROTATION.expand(2, 3, 3), torch.zeros(2, dtype=torch.float64), body
    )
    with pytest.raises(ValueError, match="unbatched"):
        body_primitives(pose, body)
