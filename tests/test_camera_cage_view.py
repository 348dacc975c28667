"""The eye-in-hand camera cannot see into the finger cage: a branch caught there is invisible to perception.

The camera sits on a bracket 13 cm above the approach axis (``assets/arm.xml``, ``camera_mount``) so that the top
finger stays out of its view; its 56 deg vertical field of view then misses the whole cage. This is why the
cloned actor closes on branches its map does not hold (``benchmarks/cage_visibility.py``: 14 of 173), and why no
filter of its own rollouts removes those collisions (docs/agents.md, "Session 23").
"""
from __future__ import annotations

import numpy as np
import pytest

from pushavoid_trl.envs import make_orchard_env

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _points_in_detector(env, points: np.ndarray) -> np.ndarray:
    """Which world points lie inside the task's entrapment detector (the cage cylinder between the fingers)."""
    physics, det = env.physics, env.task.gripper.detector
    g = physics.bind(det)
    R = np.asarray(g.xmat).reshape(3, 3)  # cylinder axis is the geom's local z
    local = (points - np.asarray(g.xpos)) @ R
    radius, half = float(g.size[0]), float(g.size[1])
    return (np.linalg.norm(local[:, :2], axis=1) < radius) & (np.abs(local[:, 2]) < half)


def _camera_ray_points(env, depths: np.ndarray) -> np.ndarray:
    """Points along every pixel's ray of the eye-in-hand camera at the given z-depths (m): (pixels x depths, 3)."""
    cam = env.physics.bind(env.task.camera.camera)
    vec = env.task.camera._rays_mj @ np.asarray(cam.xmat).reshape(3, 3).T  # world rays, unit z-depth
    return (np.asarray(cam.xpos) + vec[:, None, :] * depths[None, :, None]).reshape(-1, 3)


def test_no_camera_ray_passes_through_the_finger_cage():
    env = make_orchard_env("multi_flexible", seed=0)
    env.reset()
    depths = np.linspace(0.0, 0.6, 601)  # 1 mm steps, well past the cage (within 0.25 m of the lens)
    seen = _points_in_detector(env, _camera_ray_points(env, depths))
    assert not seen.any(), f"{int(seen.sum())} ray samples inside the cage"
    # the same check finds the cage once the rays are pointed at it, so the zero above is not the check's blind spot
    cam = env.physics.bind(env.task.camera.camera)
    centre = np.asarray(env.physics.bind(env.task.gripper.detector).xpos)
    toward = (centre - np.asarray(cam.xpos))[None, :] * np.linspace(0.0, 1.0, 11)[:, None]
    assert _points_in_detector(env, np.asarray(cam.xpos) + toward).any()
    env.close()
