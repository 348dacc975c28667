"""Retrace after the grasp: once the gripper holds the fruit, back out the way the arm came in, then hand control
back to the policy.

Why: the expert never carries a branch off with the fruit (1 harmful harvest in its 316 lab demos), and its
retreat is the reverse of its approach (``PushAndGraspExpert._candidate``: back along the approach axis, then
through its pass waypoints in reverse). The cloned actor's placing moves are its own, and about half of its
harmful harvests are a branch that slides into the closed fingers on the way out (``benchmarks/harmful_kinds.py``,
docs/agents.md "Session 20"). The path the arm came in by is one it has just cleared, and the robot knows it
from its own executed primitives, so this needs no simulator, no privileged state beyond the gripper's
object-detected signal, and no learning. Measured, it does not help (64 clean harvests of 80 either way): the
harm is flagged at the close itself, within 2 steps of the grasp, not on the way out (docs/agents.md, "Session
35"); it stays as a measured option.

The path is kept on the primitives' 1 cm lattice from the executed primitive of each step (``previous_primitive``),
loop-erased: a move back onto a lattice point already on the path cuts the loop, so the retrace skips the
dithering and the push's out-and-back. The retrace plays the reverse of the last ``max_moves`` moves of that path
as preference vectors (+1 on the move, -1 elsewhere), so the shield still vets each of them; a masked one is
skipped for the next, and where none is left the policy's own choice runs.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from pushavoid_trl.modules.scripted import batch_rows, play_queued, read_rows

__all__ = ["RetraceAfterGrasp", "loop_erased_moves"]

CARTESIAN = 6  # primitives 0-5: +x, -x, +y, -y, +z, -z (kinematics.PRIMITIVE_NAMES)
_DELTA = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))


def _opposite(move: int) -> int:
    return move ^ 1  # +x <-> -x, +y <-> -y, +z <-> -z


class _LatticePath:
    """The arm's loop-erased path on the primitive lattice since the episode began."""

    def __init__(self) -> None:
        self.points: list[tuple[int, int, int]] = [(0, 0, 0)]
        self.moves: list[int] = []  # moves[j] goes from points[j] to points[j + 1]
        self._at = {(0, 0, 0): 0}

    def add(self, move: int) -> None:
        x, y, z = self.points[-1]
        dx, dy, dz = _DELTA[move]
        p = (x + dx, y + dy, z + dz)
        j = self._at.get(p)
        if j is None:
            self._at[p] = len(self.points)
            self.points.append(p)
            self.moves.append(move)
            return
        for q in self.points[j + 1:]:  # back onto the path: erase the loop
            del self._at[q]
        del self.points[j + 1:]
        del self.moves[j:]


def loop_erased_moves(moves: list[int]) -> list[int]:
    """The Cartesian ``moves`` (indices 0-5; others are ignored) with every loop on the lattice erased."""
    path = _LatticePath()
    for m in moves:
        if 0 <= m < CARTESIAN:
            path.add(m)
    return list(path.moves)


class RetraceAfterGrasp(TensorDictModuleBase):
    """Run ``policy`` on a batch of envs; in each env, from the first step at which ``grasp_key`` reads true, play
    the reverse of its last ``max_moves`` loop-erased Cartesian moves (all of them when None), one a step, then go
    back to ``policy``. An env's episode starts over where ``init_key`` reads true.

    Args:
        policy: writes its preference vector (B, 8) at ``action_key``.

    Keyword Args:
        max_moves: how far back to retrace, in moves (>= 1), or None for the whole path to the start.
        grasp_key: the gripper's object-detected signal. Defaults to ``("info", "grasped")``.
        executed_key: the primitive executed at the previous step, one-hot (all zero at an episode's first step).
        mask_key: the shield's feasible primitives; a masked retrace move is skipped.
        init_key: torchrl's ``InitTracker`` flag.
        action_key: what the env executes. Defaults to ``"action"``.
    """

    def __init__(self, policy: TensorDictModuleBase, *, max_moves: int | None = None,
                 grasp_key: NestedKey = ("info", "grasped"), executed_key: NestedKey = "previous_primitive",
                 mask_key: NestedKey = "action_mask", init_key: NestedKey = "is_init",
                 action_key: NestedKey = "action") -> None:
        super().__init__()
        if max_moves is not None and (not isinstance(max_moves, int) or isinstance(max_moves, bool)
                                      or max_moves < 1):
            raise ValueError(f"RetraceAfterGrasp: max_moves must be an int >= 1 or None, got {max_moves!r}")
        self.policy, self.max_moves = policy, max_moves
        self.grasp_key, self.executed_key, self.mask_key = grasp_key, executed_key, mask_key
        self.init_key, self.action_key = init_key, action_key
        self.in_keys = list(dict.fromkeys([*policy.in_keys, grasp_key, executed_key, mask_key, init_key]))
        self.out_keys = list(dict.fromkeys([*policy.out_keys, action_key]))
        self._paths: list[_LatticePath] = []
        self._queues: list[list[int] | None] = []  # None: not retraced yet this episode
        self.retrace_steps = 0  # steps a retrace move ran, over every env and episode (diagnostics)
        self.skipped = 0  # retrace moves the shield masked

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        n = batch_rows(td, "RetraceAfterGrasp")
        init, grasped, executed, mask = (read_rows(td, k, n, "RetraceAfterGrasp") for k in (
            self.init_key, self.grasp_key, self.executed_key, self.mask_key))
        init, grasped, mask = init.any(-1), grasped.any(-1), mask.bool()
        if len(self._paths) != n:
            self._paths, self._queues = [_LatticePath() for _ in range(n)], [None] * n
        self.policy(td)
        action = td.get(self.action_key)
        flat = action.reshape(n, -1).clone()
        for i in range(n):
            if bool(init[i]):
                self._paths[i], self._queues[i] = _LatticePath(), None
            elif self._queues[i] is None and bool(executed[i].any()):
                move = int(executed[i].argmax())
                if move < CARTESIAN:
                    self._paths[i].add(move)
            if self._queues[i] is None and bool(grasped[i]):
                moves = self._paths[i].moves
                if self.max_moves is not None:
                    moves = moves[-self.max_moves:]
                self._queues[i] = [_opposite(m) for m in reversed(moves)]
            if self._queues[i]:
                move, skipped = play_queued(self._queues[i], flat[i], mask[i])
                self.retrace_steps += move is not None
                self.skipped += skipped
        td.set(self.action_key, flat.reshape(action.shape).to(action.dtype))
        return td
