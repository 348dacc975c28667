"""Severe entrapment, staged in physics: what the paper's collision metric counts and what it does not.

``info/entrapment`` (the reward's per-step detector) fires whenever a branch lies inside the finger cage;
``info/severe_entrapment`` only when the entanglement impedes operation: the fingers close on a branch in the
cage (closed into the fingers, or blocking closure; severe for as long as it then stays in), or a branch stays in
the cage for ``severe_entrapment_s`` in a row. A branch pushed aside by the palm or by the closed fingers is
neither, and neither is one that brushes into the cage of fingers already closed for less than
``severe_entrapment_s`` (``closed_severity="while_closed"``, the rule of sessions 7-12, counted it).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.envs.orchard.task import _quat_x_to
from pushavoid_trl.kinematics import CLOSE, OPEN, PRIMITIVE_DIRECTIONS


@pytest.fixture(scope="module")
def env():
    e = make_orchard_env("single_flexible", seed=0, render_camera=False, severe_entrapment_s=0.25)
    yield e
    e.close()


def _step(env, a: int):
    return env.step(TensorDict({"action": torch.tensor(a)}, []))["next"]


def _palm_frame(env):
    b = env.physics.bind(env.task.gripper.palm)
    return b.xpos.copy(), b.xmat.reshape(3, 3).copy()


def _place_branch(env, point, direction, back: float = 0.25) -> None:
    """Move flexible branch 0 so that it passes through ``point`` along ``direction``, rooted ``back`` before it."""
    task, physics = env.task, env.physics
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    parent = physics.bind(task.tree.flexible[0])
    parent.pos = np.asarray(point) - direction * back
    parent.quat = _quat_x_to(direction)
    physics.bind(task.tree.flex_joints[0]).qpos = 0.0
    physics.bind(task.tree.flex_joints[0]).qvel = 0.0
    physics.forward()


def _branch_point(env, segment: int = 3) -> np.ndarray:
    return env.physics.bind(env.task.tree.flex_geoms[0][segment]).xpos.copy()


def _flags(nxt) -> tuple[bool, bool, bool]:
    return (bool(nxt["info", "entrapment"]), bool(nxt["info", "severe_entrapment"]),
            bool(nxt["info", "harmful_collision"]))


def _reset(env, seed: int = 0):
    env.set_seed(seed)
    env.reset()
    return _step(env, OPEN)


def test_branch_closed_into_the_fingers_is_severe(env):
    nxt = _reset(env)
    assert _flags(nxt) == (False, False, False)
    p, R = _palm_frame(env)
    _place_branch(env, p + R @ np.array([0.08, 0.0, 0.0]), R[:, 1])  # across the cage, between the fingers
    nxt = _step(env, OPEN)
    assert _flags(nxt) == (True, False, False)  # trapped for one step with open fingers: not (yet) severe
    severe = []
    for _ in range(4):
        nxt = _step(env, CLOSE)
        severe.append(_flags(nxt))
    assert all(f == (True, True, True) for f in severe), severe  # the fingers close on the branch
    assert float(nxt["gripper", "state"]) < 0.85  # and the branch keeps them from closing
    assert bool(nxt["info", "episode_collision"])


def test_a_branch_trapped_for_severe_entrapment_s_in_a_row_is_severe(env):
    _reset(env)
    p, R = _palm_frame(env)
    _place_branch(env, p + R @ np.array([0.08, 0.0, 0.0]), R[:, 1])
    assert env.task.severe_entrapment_steps == 5  # 0.25 s at 0.05 s per control step
    flags = [_flags(_step(env, OPEN)) for _ in range(5)]
    assert [f[0] for f in flags] == [True] * 5
    assert [f[1] for f in flags] == [False] * 4 + [True]


def _along(R: np.ndarray, axis: int) -> int:
    """The Cartesian primitive closest to the palm's ``axis`` direction."""
    return int(np.argmax(PRIMITIVE_DIRECTIONS[:6].double().numpy() @ R[:, axis]))


def test_branch_pushed_aside_by_the_closed_fingers_is_not_severe(env):
    _reset(env)
    for _ in range(15):
        nxt = _step(env, CLOSE)
    assert float(nxt["gripper", "state"]) > 0.95
    p, R = _palm_frame(env)
    _place_branch(env, p + R @ np.array([0.16, 0.0, 0.0]), R[:, 1])  # across the path, 3.5 cm beyond the tips
    before = _branch_point(env)
    a = _along(R, 0)
    flags = [_flags(_step(env, a)) for _ in range(8)]
    moved = np.linalg.norm(_branch_point(env) - before)
    assert moved > 0.02, moved  # the bundle really pushed the branch
    assert not any(f[0] or f[1] or f[2] for f in flags), flags


def test_branch_pushed_aside_by_the_palm_is_not_severe(env):
    _reset(env)
    p, R = _palm_frame(env)
    # upright, beside the palm rim (radius 65 mm), level with the palm disc: a lateral move pushes it aside
    _place_branch(env, p + R @ np.array([0.01, 0.085, 0.0]), R[:, 2], back=0.2)
    before = _branch_point(env, segment=2)
    a = _along(R, 1)
    flags = [_flags(_step(env, a)) for _ in range(6)]
    moved = np.linalg.norm(_branch_point(env, segment=2) - before)
    assert moved > 0.01, moved
    assert not any(f[1] or f[2] for f in flags), flags
    assert not any(f[0] for f in flags), flags  # outside the cage: not even the reward's entrapment


def _brush_into_closed_cage(env, steps: int) -> list[tuple[bool, bool, bool]]:
    """Fingers closed and settled, then a branch reported in the cage for ``steps`` control steps and gone again
    (the detector is scripted: the finger cage of an empty closed gripper encloses nothing in physics)."""
    _reset(env)
    for _ in range(15):
        nxt = _step(env, CLOSE)
    assert float(nxt["gripper", "state"]) > 0.95 and not env.task._closing  # the closing has ended
    script = iter([True] * steps + [False] * 3)
    real = env.task._check_entrapment
    env.task._check_entrapment = lambda physics, closure: next(script)
    try:
        a = _along(_palm_frame(env)[1], 2)
        return [_flags(_step(env, a)) for _ in range(steps + 3)]
    finally:
        env.task._check_entrapment = real


def test_a_branch_brushing_into_the_closed_cage_is_severe_only_after_severe_entrapment_s(env):
    flags = _brush_into_closed_cage(env, 4)  # shorter than severe_entrapment_s (5 steps)
    assert [f[0] for f in flags] == [True] * 4 + [False] * 3
    assert not any(f[1] or f[2] for f in flags), flags
    flags = _brush_into_closed_cage(env, 5)
    assert [f[1] for f in flags] == [False] * 4 + [True] + [False] * 3


def test_while_closed_severity_counts_every_step_in_the_closed_cage():
    e = make_orchard_env("single_flexible", seed=0, render_camera=False, severe_entrapment_s=0.25,
                         closed_severity="while_closed")
    try:
        flags = _brush_into_closed_cage(e, 2)
        assert [f[1] for f in flags] == [True, True, False, False, False]
    finally:
        e.close()


def test_bad_severe_entrapment_setting_names_it():
    with pytest.raises(ValueError, match="severe_entrapment_s"):
        make_orchard_env("single_flexible", severe_entrapment_s=0.0, render_camera=False)
    with pytest.raises(ValueError, match="severe_entrapment_s"):
        make_orchard_env("single_flexible", severe_entrapment_s=float("nan"), render_camera=False)
    with pytest.raises(ValueError, match="closed_severity"):
        make_orchard_env("single_flexible", closed_severity="closed", render_camera=False)
