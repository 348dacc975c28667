"""What the scripted policy wrappers (``retrace.RetraceAfterGrasp``, ``low_grasp.LowGrasp``) share: reading their
inputs row by row from a batch of envs, and playing a queued primitive through the shield's preference vector.

Neither torchrl nor tensordict ships a trigger-then-script policy wrapper, hence these few lines.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["batch_rows", "play_queued", "read_rows"]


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


def play_queued(queue: list[int], preference: torch.Tensor, feasible: torch.Tensor) -> tuple[int | None, int]:
    """Pop ``queue``'s moves until one is ``feasible`` (the shield's mask row) and write it into ``preference`` (one
    env's row) as +1 on it and -1 elsewhere, so the shield's masked argmax runs it. Returns that move (None when
    none was left: the policy's own choice stands) and how many masked moves were skipped."""
    skipped = 0
    while queue:
        move = queue.pop(0)
        if bool(feasible[move]):
            preference.fill_(-1.0)
            preference[move] = 1.0
            return move, skipped
        skipped += 1
    return None, skipped
