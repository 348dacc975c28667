"""``benchmarks/cage_view_mount.py``: the shipped mount sees none of the cage (as ``test_camera_cage_view`` finds
by casting every pixel's ray), a pitched one sees part of it, and the gripper's own geoms hide what lies behind
them."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

from pushavoid_trl.envs import make_orchard_env
from tests.test_camera_cage_view import _points_in_detector

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import cage_view_mount  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_shipped_mount_sees_none_of_the_cage_and_a_pitched_one_part_of_it():
    env = make_orchard_env("multi_flexible", seed=0)
    env.reset()
    base = env._env
    points = cage_view_mount.cage_samples(base, 500, seed=0)
    assert _points_in_detector(base, points).all()
    in_view, seen, fruit = cage_view_mount.visibility(base, cage_view_mount.SHIPPED_HEIGHT, 0.0, points)
    assert in_view == 0.0 and seen == 0.0 and fruit
    in_view, seen, fruit = cage_view_mount.visibility(base, cage_view_mount.SHIPPED_HEIGHT, 30.0, points)
    assert 0.0 < seen < in_view and fruit  # some of the cage in view, some of that behind the gripper
    in_view, seen, _ = cage_view_mount.visibility(base, 0.06, 30.0, points)
    assert in_view > 0.9 and seen == 0.0  # low on the bracket: the cage is in view, all of it behind the top finger
    env.close()
