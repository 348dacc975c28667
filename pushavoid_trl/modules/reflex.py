"""A cage reflex: when a sensor reports a branch in the finger cage, back off with a fixed primitive sequence, then
hand control back to the policy.

Why: the lookahead expert, taking over at the first caged step, turns 10 of the shipped actor's 13 harmful
``multi_flexible`` harvests clean (docs/expert.md, "Session 24"), but BC cannot clone that recovery (docs/agents.md,
"Session 24"). A reflex needs no simulator and no learning: it asks only what an in-hand proximity or beam-break
sensor would answer, so it measures what such a sensor would buy the cloned actor as it is. The sequence is
written as preference vectors (+1 on the reflex's primitive, -1 elsewhere), so the shield still vets every step of
it. Neither torchrl nor tensordict ships a trigger-then-script policy wrapper, hence this module.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from pushavoid_trl.kinematics import PRIMITIVE_NAMES

__all__ = ["CageReflex"]


class CageReflex(TensorDictModuleBase):
    """Run ``policy``; at a step whose ``trigger_key`` reads true, play ``sequence`` instead, one primitive a step,
    then go back to ``policy``. At most ``max_reflexes`` reflexes an episode (:meth:`reset` starts one); a trigger
    during a reflex does not restart it.

    Args:
        policy: writes its preference vector (..., 8) at ``action_key``; drives one env.
        sequence: primitive names (``PRIMITIVE_NAMES``: "+x", "-x", ..., "open", "close").

    Keyword Args:
        trigger_key: the sensor, bool or 0/1 (e.g. ``("info", "entrapment")``, or ``cage_sensor``).
        max_reflexes: reflexes an episode, >= 1.
        action_key: what the env executes. Defaults to ``"action"``.
    """

    def __init__(self, policy: TensorDictModuleBase, sequence: Sequence[str], *, trigger_key: NestedKey,
                 max_reflexes: int = 1, action_key: NestedKey = "action") -> None:
        super().__init__()
        bad = [p for p in sequence if p not in PRIMITIVE_NAMES]
        if not sequence or bad:
            raise ValueError(f"CageReflex: sequence must be a non-empty list of {list(PRIMITIVE_NAMES)}, got "
                             f"{list(sequence)!r}")
        if not isinstance(max_reflexes, int) or isinstance(max_reflexes, bool) or max_reflexes < 1:
            raise ValueError(f"CageReflex: max_reflexes must be an int >= 1, got {max_reflexes!r}")
        self.policy, self.trigger_key, self.action_key = policy, trigger_key, action_key
        self.sequence = [PRIMITIVE_NAMES.index(p) for p in sequence]
        self.max_reflexes = max_reflexes
        self.in_keys = list(dict.fromkeys([*policy.in_keys, trigger_key]))
        self.out_keys = list(dict.fromkeys([*policy.out_keys, action_key]))
        self.reset()

    def reset(self) -> None:
        """A new episode: no reflex played yet."""
        self.reflexes, self._queue = 0, []
        self.trigger_steps: list[int] = []
        self._t = 0

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_size.numel() != 1:
            raise ValueError(f"CageReflex drives one env; got batch size {tuple(td.batch_size)}")
        trigger = td.get(self.trigger_key, None)
        if trigger is None:
            raise KeyError(f"CageReflex: the step's input has no {self.trigger_key!r}")
        self.policy(td)
        if not self._queue and self.reflexes < self.max_reflexes and bool(trigger.any()):
            self._queue, self.reflexes = list(self.sequence), self.reflexes + 1
            self.trigger_steps.append(self._t)
        if self._queue:
            action = td.get(self.action_key)
            pref = torch.nn.functional.one_hot(torch.tensor(self._queue.pop(0)), action.shape[-1]) * 2.0 - 1.0
            td.set(self.action_key, pref.to(action.dtype).expand_as(action).clone())
        self._t += 1
        return td
