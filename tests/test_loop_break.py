"""LoopBreak: a policy that keeps coming back to a state is made to try, there, a feasible primitive it has not yet
run from it, in its own order of preference; the first returns are its own, each env keeps its own count, a new
episode forgets them, and a state where everything feasible was tried is handed back to the policy."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from pushavoid_trl.kinematics import PRIMITIVE_NAMES, STEP
from pushavoid_trl.modules.loop_break import LoopBreak, lattice_state
from pushavoid_trl.transforms.perception import PROPRIO_DIM, PROPRIO_SLOTS

P = {name: i for i, name in enumerate(PRIMITIVE_NAMES)}
ORDER = ["-z", "+z", "close", "+x", "-x", "+y", "-y", "open"]  # the stub's preference, best first


class _Ranks(TensorDictModuleBase):
    """Prefers the primitives in ``ORDER``, whatever the state."""

    in_keys, out_keys = ["proprio"], ["action"]

    def forward(self, td):
        pref = torch.zeros(8)
        for rank, name in enumerate(ORDER):
            pref[P[name]] = 1.0 - 0.2 * rank
        td.set("action", pref.expand(*td.batch_size, 8).clone())
        return td


def _step(lb: LoopBreak, z: list[float], init: bool = False, mask: list[list[bool]] | None = None) -> list[str]:
    n = len(z)
    proprio = torch.zeros(n, PROPRIO_DIM)
    proprio[:, PROPRIO_SLOTS["ee_pos"]] = torch.tensor([[0.6, 0.0, zi] for zi in z])
    proprio[:, PROPRIO_SLOTS["phase"].start + 1] = 1.0  # Approach
    feasible = torch.ones(n, 8, dtype=torch.bool) if mask is None else torch.tensor(mask)
    td = TensorDict(proprio=proprio, action_mask=feasible, is_init=torch.full((n, 1), init), batch_size=[n])
    out = lb(td)["action"]
    return [PRIMITIVE_NAMES[i] for i in torch.where(feasible, out, torch.tensor(-9.0)).argmax(-1).tolist()]


def test_a_two_cycle_runs_the_policy_s_next_untried_primitive_at_the_third_visit():
    lb = LoopBreak(_Ranks(), revisits=2)
    a, b = 0.90, 0.90 - STEP  # the stub's -z from a lands on b; say the scene sends it back up each time
    assert _step(lb, [a], init=True) == ["-z"]  # visit 1 of a
    assert _step(lb, [a]) == ["-z"]  # visit 2 of a: still the policy's
    assert _step(lb, [a]) == ["+z"]  # visit 3: -z was tried from a, so its next choice
    assert _step(lb, [a]) == ["close"]  # then the next untried one
    assert _step(lb, [b]) == ["-z"]  # another state is the policy's until it too is revisited
    assert lb.broken == 2


def test_each_env_counts_its_own_visits_and_a_new_episode_forgets_them():
    lb = LoopBreak(_Ranks(), revisits=1)
    assert _step(lb, [0.9, 0.5], init=True) == ["-z", "-z"]
    assert _step(lb, [0.9, 0.7]) == ["+z", "-z"]  # env 0 is back; env 1 is somewhere new
    assert _step(lb, [0.9, 0.7], init=True) == ["-z", "-z"]  # a new episode in both envs


def test_a_masked_primitive_is_never_chosen_and_a_fully_tried_state_is_the_policy_s_again():
    lb = LoopBreak(_Ranks(), revisits=1)
    only = [[name in ("-z", "+z") for name in PRIMITIVE_NAMES]]  # the shield leaves two moves
    assert _step(lb, [0.9], init=True, mask=only) == ["-z"]
    assert _step(lb, [0.9], mask=only) == ["+z"]  # close is preferred but masked
    assert _step(lb, [0.9], mask=only) == ["-z"]  # both tried: the policy's choice, and the slate is clean
    assert _step(lb, [0.9], mask=only) == ["+z"]


def test_the_state_is_the_tcp_s_lattice_cell_the_gripper_and_the_phase():
    proprio = torch.zeros(PROPRIO_DIM).double()
    proprio[PROPRIO_SLOTS["ee_pos"]] = torch.tensor([0.6012, -0.0049, 0.9])
    proprio[PROPRIO_SLOTS["phase"].start + 3] = 1.0
    assert lattice_state(proprio.numpy()) == (60, 0, 90, 0, 3)
    proprio[PROPRIO_SLOTS["gripper"]] = 1.0
    assert lattice_state(proprio.numpy())[3] == 1


@pytest.mark.parametrize("revisits", [0, 1.5, True, "2"])
def test_a_bad_revisits_is_named(revisits):
    with pytest.raises(ValueError, match="revisits"):
        LoopBreak(_Ranks(), revisits=revisits)
