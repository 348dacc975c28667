"""Grasp low: when the policy first closes on the fruit with the TCP not below the fruit's centre, lower the open
gripper by whole primitive steps first, then close.

Why: the shipped actor's harvests in ``multi_flexible`` are harmful in 4 of 29 where its TCP sits a primitive step
below the fruit's centre at the grasp, against 23 of 44 level with it and 11 of 14 a step above (99 harvests;
docs/agents.md, "Session 35"); presumably the top finger of a cage closed level with the fruit or above it reaches
the branches that cross above the fruit. Whether the height itself is the cause, rather than a marker of how the
actor came in, is tested by changing the height alone at the close, which this does. On 160 fresh trials it is
mostly a marker: 49 harmful harvests become 46 (docs/agents.md, "Session 36"), so the evaluator leaves it off
unless ``low_grasp`` lists a method. It reads only ``proprio``
(the map's fruit estimate, its visibility flag and the gripper's closure), so it needs no privileged state. The moves
are written as preference vectors (+1 on the move, -1 elsewhere), so the shield still vets each of them; a
masked lowering step is skipped.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from pushavoid_trl.conventions.gripper import OPEN_CLOSURE
from pushavoid_trl.kinematics import CLOSE, PRIMITIVE_NAMES, STEP
from pushavoid_trl.modules.scripted import batch_rows, play_queued, read_rows, shield_choice
from pushavoid_trl.transforms.perception import PROPRIO_SLOTS

__all__ = ["LowGrasp"]

DOWN = PRIMITIVE_NAMES.index("-z")


class LowGrasp(TensorDictModuleBase):
    """Run ``policy`` on a batch of envs (or one). In an env whose gripper is open (``gripper`` slot at or below
    ``OPEN_CLOSURE``: so never while it holds the fruit) and whose perceived fruit is within ``reach`` of the TCP,
    the policy's first such close an episode is replaced by ``-z`` steps until the TCP's planned height is ``below`` or more under the fruit's centre (at most
    ``max_steps`` of them), then 'close'; then the policy drives again.

    Args:
        policy: writes its preference vector (B, 8) at ``action_key``.

    Keyword Args:
        below: how far under the fruit's centre to close (m), >= 0.
        max_steps: the most lowering steps (>= 1).
        reach: the TCP-to-fruit distance (m) within which a close counts as the grasp's, > 0.
        proprio_key, mask_key, init_key, action_key: the keys read and written.
    """

    def __init__(self, policy: TensorDictModuleBase, *, below: float = 0.005, max_steps: int = 2,
                 reach: float = 0.03, proprio_key: NestedKey = "proprio", mask_key: NestedKey = "action_mask",
                 init_key: NestedKey = "is_init", action_key: NestedKey = "action") -> None:
        super().__init__()
        if not (isinstance(below, (int, float)) and math.isfinite(below) and below >= 0):
            raise ValueError(f"LowGrasp: below must be a finite float >= 0, got {below!r}")
        if not isinstance(max_steps, int) or isinstance(max_steps, bool) or max_steps < 1:
            raise ValueError(f"LowGrasp: max_steps must be an int >= 1, got {max_steps!r}")
        if not (isinstance(reach, (int, float)) and math.isfinite(reach) and reach > 0):
            raise ValueError(f"LowGrasp: reach must be a finite float > 0, got {reach!r}")
        self.policy, self.below, self.max_steps, self.reach = policy, float(below), max_steps, float(reach)
        self.proprio_key, self.mask_key = proprio_key, mask_key
        self.init_key, self.action_key = init_key, action_key
        self.in_keys = list(dict.fromkeys([*policy.in_keys, proprio_key, mask_key, init_key]))
        self.out_keys = list(dict.fromkeys([*policy.out_keys, action_key]))
        self._queues: list[list[int] | None] = []  # None: this episode's grasp not gated yet
        self.gated = 0  # closes replaced (diagnostics)
        self.lowering_steps = 0

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        n = batch_rows(td, "LowGrasp")
        init, proprio, mask = (read_rows(td, k, n, "LowGrasp") for k in (self.init_key, self.proprio_key,
                                                                          self.mask_key))
        init, mask = init.any(-1), mask.bool()
        if len(self._queues) != n:
            self._queues = [None] * n
        self.policy(td)
        action = td.get(self.action_key)
        flat = action.reshape(n, -1).clone()
        executed = shield_choice(flat, mask)
        rel = proprio[:, PROPRIO_SLOTS["fruit_rel"]]
        seen = proprio[:, PROPRIO_SLOTS["fruit_visible"]].reshape(n) > 0.5
        open_ = proprio[:, PROPRIO_SLOTS["gripper"]].reshape(n) <= OPEN_CLOSURE
        for i in range(n):
            if bool(init[i]):
                self._queues[i] = None
            if (self._queues[i] is None and int(executed[i]) == CLOSE and bool(seen[i]) and bool(open_[i])
                    and float(rel[i].norm()) <= self.reach):
                height = -float(rel[i, 2])  # TCP above the fruit's centre (m)
                steps = min(max(math.ceil((height + self.below) / STEP - 1e-9), 0), self.max_steps)
                self._queues[i] = [DOWN] * steps + [CLOSE]
                self.gated += 1
            if self._queues[i]:
                move, _ = play_queued(self._queues[i], flat[i], mask[i])
                self.lowering_steps += move == DOWN
        td.set(self.action_key, flat.reshape(action.shape).to(action.dtype))
        return td
