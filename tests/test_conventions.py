"""One source of truth: the gripper geometry and the camera spec live in pushavoid_trl.conventions, and the world
(MJCF entities), the shield's capsules (ArmKinematics), the expert and the scenario generator all read them."""
import ast
from pathlib import Path

import numpy as np
import pytest
import torch

from pushavoid_trl.conventions import gripper as G
from pushavoid_trl.conventions.camera import EYE_IN_HAND, intrinsics_from_fovy

pytest.importorskip("mujoco")

ROOT = Path(__file__).resolve().parents[1] / "pushavoid_trl"


def test_gripper_entity_is_built_from_the_conventions():
    from pushavoid_trl.envs.orchard.entities import Gripper

    g = Gripper()
    assert float(g.palm_geom.size[0]) == G.PALM_RADIUS
    assert tuple(g.palm_geom.fromto[[0, 3]]) == (0.0, G.PALM_LENGTH)
    for body, geom, act in zip(g.fingers, g.finger_geoms, g.actuators):
        assert np.isclose(np.linalg.norm(body.pos), G.R_OPEN)
        assert tuple(geom.fromto[[0, 3]]) == G.FINGER_X and float(geom.size[0]) == G.FINGER_RADIUS
        assert tuple(act.ctrlrange) == (0.0, G.TRAVEL)


def test_shield_capsules_use_the_same_gripper():
    from pushavoid_trl.kinematics import ArmKinematics

    kin = ArmKinematics(dtype=torch.float64)
    q = torch.zeros(4, dtype=torch.float64)
    W = kin.wrist_pose(q)
    for closure, r in ((0.0, G.R_OPEN), (1.0, G.R_CLOSED)):
        a, b, radii = kin.capsules(q, closure)
        assert radii[:3].tolist() == [G.FINGER_RADIUS] * 3 and float(radii[3]) == G.PALM_RADIUS
        a_wrist = (torch.linalg.inv(W) @ torch.cat([a, torch.ones(5, 1, dtype=a.dtype)], -1).T).T[:, :3]
        assert torch.allclose(a_wrist[:3, 0], torch.full((3,), G.FINGER_X[0], dtype=a.dtype))
        assert torch.allclose(a_wrist[:3, 1:].norm(dim=-1), torch.full((3,), r, dtype=a.dtype))


def test_camera_spec_is_the_one_the_world_and_scenarios_use():
    from pushavoid_trl.envs.orchard.entities import EyeInHandCamera
    from pushavoid_trl.envs.orchard.scenarios import _ObservationCamera

    cam = EyeInHandCamera()
    assert float(cam.camera.fovy) == EYE_IN_HAND.fovy_deg
    assert (cam.width, cam.height, cam.max_range) == (EYE_IN_HAND.width, EYE_IN_HAND.height, EYE_IN_HAND.max_range)
    np.testing.assert_array_equal(cam.K, intrinsics_from_fovy(56.0, 64, 40))
    obs = _ObservationCamera(np.array([0.5, 0.6, 1.4]))
    np.testing.assert_array_equal(obs.K, cam.K)
    assert obs.size == (EYE_IN_HAND.width, EYE_IN_HAND.height)


@pytest.mark.parametrize("package", ["envs", "gaussians", "conventions"])
def test_world_and_map_do_not_import_perception(package):
    """Conventions sit below the world, perception and the map: world/map code never imports perception/."""
    bad = []
    for path in (ROOT / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else \
                [a.name for a in node.names] if isinstance(node, ast.Import) else []
            bad += [f"{path.name}: {n}" for n in names if n.startswith("pushavoid_trl.perception")]
            if package == "conventions":
                bad += [f"{path.name}: {n}" for n in names
                        if n.startswith("pushavoid_trl") and not n.startswith("pushavoid_trl.conventions")]
    assert not bad, bad


def test_old_perception_paths_still_import():
    from pushavoid_trl.conventions import camera, classes
    from pushavoid_trl.perception import camera as old_camera
    from pushavoid_trl.perception import classes as old_classes

    assert old_camera.pixel_rays is camera.pixel_rays and old_classes.RIGID == classes.RIGID
