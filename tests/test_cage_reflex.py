"""CageReflex: a sensor reading plays a fixed primitive sequence through the shield's preference vector, once per
trigger and at most ``max_reflexes`` an episode, and the policy drives every other step."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from pushavoid_trl.kinematics import PRIMITIVE_NAMES
from pushavoid_trl.modules.reflex import CageReflex

TRIGGER = ("info", "entrapment")


class _Forward(TensorDictModuleBase):
    """Always prefers "+x" (the approach)."""

    in_keys, out_keys = ["observation"], ["action"]

    def forward(self, td):
        td.set("action", torch.nn.functional.one_hot(torch.zeros(1, dtype=torch.long), 8).float() * 2 - 1)
        return td


def _run(reflex: CageReflex, triggers: list[bool]) -> list[str]:
    out = []
    for t in triggers:
        td = TensorDict({"observation": torch.zeros(1, 3), "info": {"entrapment": torch.tensor([[t]])}}, [1])
        out.append(PRIMITIVE_NAMES[int(reflex(td)["action"].argmax(-1))])
    return out


def test_a_trigger_plays_the_sequence_then_the_policy_drives_again():
    reflex = CageReflex(_Forward(), ["-x", "-x", "-z"], trigger_key=TRIGGER, max_reflexes=2)
    # triggers at step 2 and, still caged, during the reflex (no restart); again at step 6 (the second reflex);
    # again at step 10 (none left)
    triggers = [False, False, True, True, False, False, True, False, False, False, True, False]
    assert _run(reflex, triggers) == ["+x", "+x", "-x", "-x", "-z", "+x", "-x", "-x", "-z", "+x", "+x", "+x"]
    assert reflex.trigger_steps == [2, 6] and reflex.reflexes == 2
    reflex.reset()
    assert _run(reflex, [True, False]) == ["-x", "-x"]


@pytest.mark.parametrize("sequence, max_reflexes, message", [
    ([], 1, "sequence must be a non-empty list"),
    (["back"], 1, "sequence must be a non-empty list"),
    (["-x"], 0, "max_reflexes must be an int >= 1"),
])
def test_bad_reflex_settings_are_named(sequence, max_reflexes, message):
    with pytest.raises(ValueError, match=message):
        CageReflex(_Forward(), sequence, trigger_key=TRIGGER, max_reflexes=max_reflexes)


def test_a_step_without_the_sensor_is_named():
    reflex = CageReflex(_Forward(), ["-x"], trigger_key=TRIGGER)
    with pytest.raises(KeyError, match="no \\('info', 'entrapment'\\)"):
        reflex(TensorDict({"observation": torch.zeros(1, 3)}, [1]))
