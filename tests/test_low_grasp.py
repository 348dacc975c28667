"""LowGrasp: the policy's first close at the fruit becomes whole -z steps down to ``below`` under the perceived
fruit centre, then 'close'; a close away from the fruit, unseen, or with the gripper shut passes, each env keeps its
own state, and the policy drives every other step; no privileged key is read."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from pushavoid_trl.kinematics import PRIMITIVE_NAMES
from pushavoid_trl.modules.low_grasp import LowGrasp
from pushavoid_trl.transforms.perception import PROPRIO_DIM, PROPRIO_SLOTS

P = {name: i for i, name in enumerate(PRIMITIVE_NAMES)}


class _Wants(TensorDictModuleBase):
    """Prefers whatever primitive each env's ``want`` names."""

    in_keys, out_keys = ["want"], ["action"]

    def forward(self, td):
        td.set("action", torch.nn.functional.one_hot(td["want"], 8).float() * 2 - 1)
        return td


def _step(gate, want: list[str], height: list[float], *, dist: float = 0.01, gripper: float = 0.0,
          seen: bool = True, init: bool = False, masked: str | None = None) -> list[str]:
    """One call; ``height``: each env's TCP height above the perceived fruit centre (m)."""
    n = len(want)
    proprio = torch.zeros(n, PROPRIO_DIM)
    rel = torch.zeros(n, 3)
    rel[:, 0] = (dist ** 2 - torch.tensor(height) ** 2).clamp(min=0).sqrt()
    rel[:, 2] = -torch.tensor(height)  # fruit_rel = fruit - ee
    proprio[:, PROPRIO_SLOTS["fruit_rel"]] = rel
    proprio[:, PROPRIO_SLOTS["fruit_visible"]] = float(seen)
    proprio[:, PROPRIO_SLOTS["gripper"]] = gripper
    mask = torch.ones(n, 8, dtype=torch.bool)
    if masked is not None:
        mask[:, P[masked]] = False
    td = TensorDict({"want": torch.tensor([P[w] for w in want]), "proprio": proprio, "action_mask": mask,
                     "is_init": torch.full((n, 1), init)}, [n])
    return [PRIMITIVE_NAMES[int(a)] for a in gate(td)["action"].argmax(-1)]


def test_a_level_close_is_lowered_one_step_and_one_above_two_then_the_policy_drives():
    gate = LowGrasp(_Wants())
    assert _step(gate, ["+x", "+x"], [0.0, 0.01]) == ["+x", "+x"]
    assert _step(gate, ["close", "close"], [0.0, 0.01]) == ["-z", "-z"]
    assert _step(gate, ["close", "close"], [-0.01, 0.0]) == ["close", "-z"]
    assert _step(gate, ["close", "close"], [-0.01, -0.01]) == ["close", "close"]
    # once per episode: the next close at the fruit is the policy's own
    assert _step(gate, ["+z", "+z"], [-0.01, -0.01]) == ["+z", "+z"]
    assert _step(gate, ["close", "close"], [0.0, 0.0]) == ["close", "close"]
    assert gate.gated == 2 and gate.lowering_steps == 3
    # a new episode gates again
    assert _step(gate, ["close", "+x"], [0.0, 0.0], init=True) == ["-z", "+x"]


def test_a_close_already_below_the_centre_is_left_alone():
    gate = LowGrasp(_Wants(), below=0.005)
    assert _step(gate, ["close"], [-0.006]) == ["close"]
    assert gate.lowering_steps == 0


@pytest.mark.parametrize("kw", [dict(dist=0.2), dict(gripper=0.9), dict(seen=False)])
def test_a_close_away_from_the_fruit_or_unseen_or_with_the_gripper_shut_passes(kw):
    gate = LowGrasp(_Wants())
    assert _step(gate, ["close"], [0.0], **kw) == ["close"]
    assert gate.gated == 0


def test_a_masked_lowering_step_is_skipped_for_the_close():
    gate = LowGrasp(_Wants())
    assert _step(gate, ["close"], [0.0], masked="-z") == ["close"]
    assert gate.lowering_steps == 0


@pytest.mark.parametrize("kw, message", [
    (dict(below=-0.01), "below must be a finite float >= 0"),
    (dict(below=float("nan")), "below must be a finite float >= 0"),
    (dict(max_steps=0), "max_steps must be an int >= 1"),
    (dict(reach=0.0), "reach must be a finite float > 0"),
])
def test_bad_settings_are_named(kw, message):
    with pytest.raises(ValueError, match=message):
        LowGrasp(_Wants(), **kw)


def test_a_step_without_proprio_is_named():
    td = TensorDict({"want": torch.zeros(1, dtype=torch.long), "action_mask": torch.ones(1, 8, dtype=torch.bool),
                     "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1])
    with pytest.raises(KeyError, match="no 'proprio'"):
        LowGrasp(_Wants())(td)
    assert not any(isinstance(k, tuple) and k[0] == "info" for k in LowGrasp(_Wants()).in_keys)
