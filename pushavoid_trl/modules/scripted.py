"""What the scripted policy wrappers (``retrace.RetraceAfterGrasp``, ``low_grasp.LowGrasp``, ``loop_break.LoopBreak``,
``direct_place.DirectPlace``) share: reading their inputs row by row from a batch of envs, the primitive the shield
will run for a preference vector, and playing a chosen primitive through the shield's preference vector.

Neither torchrl nor tensordict ships a trigger-then-script policy wrapper, hence these few lines.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["batch_rows", "play", "play_queued", "read_rows", "shield_choice"]


def batch_rows(td: TensorDictBase, owner: str) -> int:
    """The number of envs in ``td``: a batch (B,) or one env; a deeper batch is refused, naming ``owner``."""
    if td.batch_dims > 1:
        raise ValueError(f"{owner} takes a batch of envs (B,) or one env; got batch size {tuple(td.batch_size)}")
    return max(td.batch_size.numel(), 1)


def read_rows(td: TensorDictBase, key: NestedKey, n: int, owner: str) -> torch.Tensor:
    """``td[key]`` as (n, -1); a missing key is named, with ``owner``."""
    value = td.get(key, None)
    if value is None:
        raise KeyError(f"{owner}: the step's input has no {key!r}")
    return value.reshape(n, -1)


def shield_choice(preference: torch.Tensor, feasible: torch.Tensor) -> torch.Tensor:
    """The primitive the shield's masked argmax runs for ``preference`` (..., A) under ``feasible`` (its mask, ...,
    A): the best feasible one. (``MaskedArgmax`` breaks an exact tie by margin; a wrapper reads the choice before the
    shield's margins exist, and an actor's tanh preferences do not tie.)"""
    return torch.where(feasible, preference, torch.full_like(preference, -math.inf)).argmax(-1)


def play(preference: torch.Tensor, move: int) -> None:
    """Write ``move`` into ``preference`` (one env's row) as +1 on it and -1 elsewhere, so the shield runs it where
    its mask allows it."""
    preference.fill_(-1.0)
    preference[move] = 1.0


def play_queued(queue: list[int], preference: torch.Tensor, feasible: torch.Tensor) -> tuple[int | None, int]:
    """Pop ``queue``'s moves until one is ``feasible`` (the shield's mask row) and write it into ``preference`` (one
    env's row) as +1 on it and -1 elsewhere, so the shield's masked argmax runs it. Returns that move (None when
    none was left: the policy's own choice stands) and how many masked moves were skipped."""
    skipped = 0
    while queue:
        move = queue.pop(0)
        if bool(feasible[move]):
            play(preference, move)
            return move, skipped
        skipped += 1
    return None, skipped
