"""GripperNoOpMask: 'open' on an open gripper, 'close' on a closed one, and a command whose fingers have not
moved for ``patience`` executions are masked; the last feasible primitive never is; the expert is untouched."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from pushavoid_trl.kinematics import CLOSE, OPEN
from pushavoid_trl.transforms.gripper_mask import GripperNoOpMask

KEY = ("gripper", "state")


def _td(closure, mask=None, executed=None) -> TensorDict:
    closure = torch.as_tensor(closure, dtype=torch.float32).reshape(-1, 1)
    n = closure.shape[0]
    td = TensorDict({KEY: closure, "action_mask": torch.ones(n, 8, dtype=torch.bool) if mask is None else mask},
                    batch_size=[n])
    if executed is not None:
        td.set(("shield", "action_index"), torch.as_tensor(executed).reshape(n, 1))
    return td


def test_open_is_masked_on_an_open_gripper_and_close_on_a_closed_one():
    out = GripperNoOpMask()._call(_td([0.0, 0.1, 0.5, 0.97]))["action_mask"]
    assert out[:, OPEN].tolist() == [False, False, True, True]
    assert out[:, CLOSE].tolist() == [True, True, True, False]
    assert out[:, :OPEN].all()  # motions untouched


def test_the_last_feasible_primitive_is_never_masked():
    only_open = torch.zeros(1, 8, dtype=torch.bool)
    only_open[0, OPEN] = True
    out = GripperNoOpMask()._call(_td([0.0], mask=only_open))["action_mask"]
    assert torch.equal(out, only_open)


def test_a_command_that_moves_nothing_is_masked_after_patience_executions_until_the_fingers_move():
    t = GripperNoOpMask(patience=3, open_patience=None)  # None: open shares patience
    prev = t._reset(None, _td([0.23]))  # fingers held open at 0.23 by a branch
    masked = []
    for _ in range(4):
        nxt = t._step(prev, _td([0.23], executed=[OPEN]))
        masked.append(not bool(nxt["action_mask"][0, OPEN]))
        prev = nxt
    assert masked == [False, False, True, True]
    nxt = t._step(prev, _td([0.40], executed=[4]))  # the branch lets go: the closure moves
    assert nxt["action_mask"][0, OPEN] and nxt["shield", "gripper_stall"][0, :2].tolist() == [0.0, 0.0]


def test_open_patience_masks_a_held_open_sooner_and_leaves_close_its_own_patience():
    t = GripperNoOpMask(patience=3, open_patience=1)
    prev = t._reset(None, _td([0.14, 0.40]))  # env 0: fingers held by a branch; env 1: closed on the fruit
    nxt = t._step(prev, _td([0.14, 0.40], executed=[OPEN, CLOSE]))
    assert not nxt["action_mask"][0, OPEN] and nxt["action_mask"][1, CLOSE]  # one stalled open is enough
    for _ in range(2):
        nxt = t._step(nxt, _td([0.14, 0.40], executed=[4, CLOSE]))
    assert not nxt["action_mask"][1, CLOSE]  # close keeps patience=3
    assert GripperNoOpMask(patience=5, open_patience=None).open_patience == 5  # None: the shared patience


def test_a_partial_reset_clears_only_the_reset_envs_stall():
    t = GripperNoOpMask(patience=1)
    prev = t._reset(None, _td([0.3, 0.3]))
    prev = t._step(prev, _td([0.3, 0.3], executed=[CLOSE, CLOSE]))
    assert not prev["action_mask"][:, CLOSE].any()
    prev.set("_reset", torch.tensor([[True], [False]]))
    out = t._reset(prev, _td([0.3, 0.3]))
    assert out["action_mask"][:, CLOSE].tolist() == [True, False]


@pytest.mark.parametrize(("kwargs", "name"), [({"open_below": 0.9, "closed_above": 0.5}, "open_below"),
                                               ({"patience": 0}, "patience"), ({"stall_tol": -1.0}, "stall_tol"),
                                               ({"open_patience": 0}, "open_patience")])
def test_bad_settings_are_named(kwargs, name):
    with pytest.raises(ValueError, match=name):
        GripperNoOpMask(**kwargs)


def test_nan_closure_is_named():
    with pytest.raises(ValueError, match="non-finite"):
        GripperNoOpMask()._call(_td([float("nan")]))


def test_the_expert_through_the_pipeline_is_the_same_with_and_without_the_mask():
    """The expert never commands a no-op, so the mask changes nothing it does (the demos stay valid). Seed 600
    holds its fingers open on a branch for two 'open's in a row, as many as ``open_patience`` lets pass."""
    import pushavoid_trl
    from pushavoid_trl.modules.expert import PushAndGraspExpert

    runs = []
    for on in (True, False):
        env = pushavoid_trl.make_env("single_flexible", seed=600, max_steps=400, mask_gripper_noops=on)
        expert = PushAndGraspExpert(env, action_key="expert_index", pref_key="action")
        with torch.no_grad():
            runs.append(env.rollout(400, expert, break_when_any_done=True))
        env.close()
    with_mask, without = runs
    assert bool(with_mask["next", "info", "harvested"][-1])
    assert with_mask["next", "shield", "gripper_stall"][:, 0].max() == GripperNoOpMask().open_patience == 2
    assert torch.equal(with_mask["next", "shield", "action_index"], without["next", "shield", "action_index"])
    assert torch.equal(with_mask["next", "observation"], without["next", "observation"])
