"""Loop break: where the policy comes back to a state it has already left ``revisits`` times this episode, run
its best feasible primitive not yet executed from that state, instead of the one it ran there before.

Why: the shipped actor is deterministic and nearly memoryless, and on the 1 cm primitive lattice a state it
revisits with the same action is a loop it cannot leave. Its failed validation trials are such loops: 10 of the 12
on ``seed=9|10`` are two opposite moves alternating until the 600-step limit, 4 of them within 4 cm of the fruit
in the approach (``benchmarks/bc_failures.py``; docs/agents.md "Session 40"). Each failure also counts its full
30 s in the paper's time metric (every localized attempt), so the loops cost most of the time target's gap. Under
this wrapper (``revisits=5``) the actor harvests 153 of those 160 trials against 148, in 13.53 s against 14.02 s,
with as many clean harvests (115 against 113), and on ``seed=7|8`` the same 151 in 13.58 s against 13.76 s; at
``revisits=2`` it also disturbs episodes that would have ended cleanly (24 trials change their clean outcome
against 8).

A state is the TCP's lattice cell (its position rounded to the primitive step), the gripper open or closed, and
the task's phase, all read from ``proprio``. At a state visited for the ``revisits + 1``-th time or more, the
primitives already executed from it are struck from the shield's feasible set for this step, and the policy's own
preference picks among the rest; when every feasible primitive has been tried there, the tried set of that state
is cleared and the policy's choice stands. The written action is a preference vector (+1 on the chosen move, -1
elsewhere), so the shield still vets it. Off in the evaluator unless ``loop_break`` lists a method (not in the
paper).
"""
from __future__ import annotations

import numpy as np
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from pushavoid_trl.conventions.gripper import OPEN_CLOSURE
from pushavoid_trl.kinematics import STEP
from pushavoid_trl.modules.scripted import batch_rows, play, read_rows, shield_choice
from pushavoid_trl.transforms.perception import PROPRIO_SLOTS

__all__ = ["LoopBreak", "lattice_state"]


def lattice_state(proprio: np.ndarray, step: float = STEP) -> tuple[int, ...]:
    """One env's state as the loop detector sees it: the TCP's cell on the ``step`` lattice, whether the gripper
    is closed, and the phase slot (``proprio`` (25,), ``PROPRIO_SLOTS``)."""
    cell = np.rint(proprio[PROPRIO_SLOTS["ee_pos"]] / step).astype(np.int64)
    closed = int(proprio[PROPRIO_SLOTS["gripper"]][0] > OPEN_CLOSURE)
    phase = int(np.argmax(proprio[PROPRIO_SLOTS["phase"]]))
    return (*cell.tolist(), closed, phase)


class LoopBreak(TensorDictModuleBase):
    """Run ``policy`` on a batch of envs (or one); in an env back at a state it has left ``revisits`` times or more
    this episode, replace its action by its best feasible primitive not yet executed from there.

    Args:
        policy: writes its preference vector (B, n) at ``action_key``.

    Keyword Args:
        revisits: how many earlier visits of a state are let through before its tried primitives are struck
            (>= 1: the first return is left alone, since a push can change the scene between two visits).
        proprio_key, mask_key, init_key, action_key: the keys read and written.
    """

    def __init__(self, policy: TensorDictModuleBase, *, revisits: int = 5, proprio_key: NestedKey = "proprio",
                 mask_key: NestedKey = "action_mask", init_key: NestedKey = "is_init",
                 action_key: NestedKey = "action") -> None:
        super().__init__()
        if not isinstance(revisits, int) or isinstance(revisits, bool) or revisits < 1:
            raise ValueError(f"LoopBreak: revisits must be an int >= 1, got {revisits!r}")
        self.policy, self.revisits = policy, revisits
        self.proprio_key, self.mask_key = proprio_key, mask_key
        self.init_key, self.action_key = init_key, action_key
        self.in_keys = list(dict.fromkeys([*policy.in_keys, proprio_key, mask_key, init_key]))
        self.out_keys = list(dict.fromkeys([*policy.out_keys, action_key]))
        self._visits: list[dict[tuple[int, ...], int]] = []  # per env: state -> visits this episode
        self._tried: list[dict[tuple[int, ...], set[int]]] = []  # per env: state -> primitives executed from it
        self.broken = 0  # steps whose action was replaced (diagnostics)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        n = batch_rows(td, "LoopBreak")
        init = read_rows(td, self.init_key, n, "LoopBreak").any(-1)
        proprio = read_rows(td, self.proprio_key, n, "LoopBreak").double().numpy()
        mask = read_rows(td, self.mask_key, n, "LoopBreak").bool()
        if len(self._visits) != n:
            self._visits, self._tried = [{} for _ in range(n)], [{} for _ in range(n)]
        self.policy(td)
        action = td.get(self.action_key)
        flat = action.reshape(n, -1).clone()
        for i in range(n):
            if bool(init[i]):
                self._visits[i].clear()
                self._tried[i].clear()
            state = lattice_state(proprio[i])
            seen = self._visits[i].get(state, 0)
            self._visits[i][state] = seen + 1
            tried = self._tried[i].setdefault(state, set())
            if seen >= self.revisits and tried:
                allowed = mask[i].clone()
                allowed[list(tried)] = False
                if not bool(allowed.any()):  # every feasible move was tried here: start over with the policy's
                    tried.clear()
                else:
                    play(flat[i], int(shield_choice(flat[i], allowed)))
                    self.broken += 1
            tried.add(int(shield_choice(flat[i], mask[i])))  # what the shield will run from here
        td.set(self.action_key, flat.reshape(action.shape).to(action.dtype))
        return td
