"""RetraceAfterGrasp: after the first grasped step an env plays the reverse of its loop-erased approach through the
shield's preference vector, a masked move is skipped, each env and episode keeps its own path, and the policy
drives every other step."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from pushavoid_trl.kinematics import PRIMITIVE_NAMES
from pushavoid_trl.modules.retrace import RetraceAfterGrasp, loop_erased_moves

P = {name: i for i, name in enumerate(PRIMITIVE_NAMES)}


class _Prefers(TensorDictModuleBase):
    """Always prefers "+z" (what the cloned actor might lift the fruit by)."""

    in_keys, out_keys = ["observation"], ["action"]

    def forward(self, td):
        n = td.batch_size[0]
        td.set("action", torch.nn.functional.one_hot(torch.full((n,), P["+z"]), 8).float() * 2 - 1)
        return td


def _step(retrace, executed: list[str | None], grasped: list[bool], init: list[bool],
          masked: list[str | None] | None = None) -> list[str]:
    """One call on a batch of len(executed) envs; returns the primitive each env is sent."""
    n = len(executed)
    prev = torch.zeros(n, 8)
    for i, e in enumerate(executed):
        if e is not None:
            prev[i, P[e]] = 1.0
    mask = torch.ones(n, 8, dtype=torch.bool)
    for i, m in enumerate(masked or [None] * n):
        if m is not None:
            mask[i, P[m]] = False
    td = TensorDict({"observation": torch.zeros(n, 3), "previous_primitive": prev, "action_mask": mask,
                     "is_init": torch.tensor(init)[:, None], "info": {"grasped": torch.tensor(grasped)[:, None]}},
                    [n])
    return [PRIMITIVE_NAMES[int(a)] for a in retrace(td)["action"].argmax(-1)]


def test_loops_on_the_lattice_are_erased():
    x, mx, y, my, z = P["+x"], P["-x"], P["+y"], P["-y"], P["+z"]
    assert loop_erased_moves([x, x, mx]) == [x]  # an immediate back-step
    assert loop_erased_moves([x, y, mx, my, z]) == [z]  # a square back to the start
    assert loop_erased_moves([z, P["close"], x, P["open"]]) == [z, x]  # the gripper's commands are not moves


def test_after_the_grasp_the_env_reverses_its_approach_then_the_policy_drives():
    retrace = RetraceAfterGrasp(_Prefers())
    assert _step(retrace, [None], [False], [True]) == ["+z"]
    for move in ["+x", "+x", "+y", "-y", "+x"]:  # +y, -y: a loop, erased
        assert _step(retrace, [move], [False], [False]) == ["+z"]
    # 'close' executed, the grasp detected: back out -x, -x, -x, then the policy again
    got = [_step(retrace, ["close"], [True], [False])]
    got += [_step(retrace, [m], [True], [False]) for m in ["-x", "-x", "-x", "-x"]]
    assert got == [["-x"], ["-x"], ["-x"], ["+z"], ["+z"]]
    assert retrace.retrace_steps == 3 and retrace.skipped == 0


def test_max_moves_retraces_only_the_last_moves_and_a_masked_move_is_skipped():
    retrace = RetraceAfterGrasp(_Prefers(), max_moves=2)
    _step(retrace, [None], [False], [True])
    for move in ["+z", "+x", "+y"]:
        _step(retrace, [move], [False], [False])
    # the last two moves were +x, +y: the retrace is -y, -x; -y is masked, so -x runs at once
    assert _step(retrace, ["close"], [True], [False], masked=["-y"]) == ["-x"]
    assert _step(retrace, ["-x"], [True], [False]) == ["+z"]
    assert retrace.skipped == 1


def test_each_env_and_each_episode_keeps_its_own_path():
    retrace = RetraceAfterGrasp(_Prefers())
    _step(retrace, [None, None], [False, False], [True, True])
    _step(retrace, ["+x", "-y"], [False, False], [False, False])
    # env 0 grasps and retraces; env 1 drives on
    assert _step(retrace, ["close", "+x"], [True, False], [False, False]) == ["-x", "+z"]
    # env 0's episode ends and a new one begins: no path yet, so a grasp there retraces nothing
    assert _step(retrace, [None, "+x"], [True, True], [True, False]) == ["+z", "-x"]
    assert _step(retrace, [None, "-x"], [True, True], [False, False]) == ["+z", "-x"]
    assert _step(retrace, [None, "-x"], [True, True], [False, False]) == ["+z", "+y"]


@pytest.mark.parametrize("max_moves", [0, -1, 2.5, True])
def test_a_bad_max_moves_is_named(max_moves):
    with pytest.raises(ValueError, match="max_moves must be an int >= 1 or None"):
        RetraceAfterGrasp(_Prefers(), max_moves=max_moves)


def test_a_step_without_the_grasp_signal_is_named():
    td = TensorDict({"observation": torch.zeros(1, 3), "previous_primitive": torch.zeros(1, 8),
                     "action_mask": torch.ones(1, 8, dtype=torch.bool), "is_init": torch.ones(1, 1, dtype=torch.bool)},
                    [1])
    with pytest.raises(KeyError, match="no \\('info', 'grasped'\\)"):
        RetraceAfterGrasp(_Prefers())(td)
