"""``previous_primitive``: the primitive the last step executed, one-hot, as an input an actor may read.

A memoryless actor over discrete primitives can fall into a two-move limit cycle: in state A it prefers +y,
which leads to a state B where it prefers -y, which leads back to A. The cloned actor's failures were mostly such
cycles (docs/figures/bc_failures_s9.md: 5 of its 8 failed validation trials). The expert reverses its last move on
0.6% of its demo steps, so an actor that sees the move it just made learns that a reversal is out of character,
which breaks the cycle (docs/agents.md, ``algo.previous_primitive``). The key is beside ``observation`` (425-d,
unchanged), so actors that do not read it are untouched.

torchrl has no such transform: its ``CatFrames`` stacks past observations, not past actions, and the executed
primitive exists only after the shield's masked argmax, which writes it to ``shield/action_index`` (-1 before the
first step). This transform turns that index into the one-hot; a stored transition that lacks the key gets it from
its neighbours with :func:`previous_primitive_from_transitions`.

``primitive_history`` (``algo.primitive_history`` = K > 1) is the last K of those one-hots, oldest first: torchrl's
``CatFrames`` over ``previous_primitive`` (:func:`make_primitive_history`), rebuilt for stored demos by
:func:`primitive_history_from_transitions`. One move does not tell the expert's stage apart (the rise and the settle
of its sweep are the same +z/-z moves wherever they come), and when to open the fingers is what a cloned actor got
wrong most (docs/agents.md, "Session 16").
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import CatFrames, Transform

from pushavoid_trl.transforms.shield import INDEX_KEY

__all__ = ["PREVIOUS_PRIMITIVE_KEY", "PRIMITIVE_HISTORY_KEY", "PreviousPrimitive", "make_primitive_history",
           "previous_primitive_from_transitions", "primitive_history_from_transitions"]

PREVIOUS_PRIMITIVE_KEY = "previous_primitive"
PRIMITIVE_HISTORY_KEY = "primitive_history"


def _one_hot(index: torch.Tensor, n: int) -> torch.Tensor:
    """(..., 1) int64 in [-1, n) -> (..., n) float32; -1 (no step yet) is all zeros."""
    index = index.long()
    if index.shape[-1:] != (1,):
        raise ValueError(f"PreviousPrimitive: the executed index must end in dim 1, got shape {tuple(index.shape)}")
    if ((index < -1) | (index >= n)).any():
        raise ValueError(f"PreviousPrimitive: executed index outside [-1, {n}): {index.flatten()[:8].tolist()}")
    return F.one_hot(index.clamp(min=0).squeeze(-1), n).float() * (index >= 0).float()


class PreviousPrimitive(Transform):
    """-> ``previous_primitive`` (..., num_actions) f32: one-hot of the primitive executed by the step that led
    here, zeros after a reset. Put it after the shield's ``MaskedArgmax`` (which publishes ``index_key`` in the
    step's ``next``). Stateless: a partial reset zeroes the reset envs only (torchrl merges the reset's output
    where ``_reset`` is set)."""

    def __init__(self, num_actions: int = 8, *, index_key: NestedKey = INDEX_KEY,
                 out_key: NestedKey = PREVIOUS_PRIMITIVE_KEY) -> None:
        if isinstance(num_actions, bool) or not isinstance(num_actions, int) or num_actions < 1:
            raise ValueError(f"PreviousPrimitive: num_actions must be a positive int, got {num_actions!r}")
        super().__init__(in_keys=[index_key], out_keys=[out_key])
        self.num_actions, self.index_key, self.out_key = num_actions, index_key, out_key

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        index = next_tensordict.get(self.index_key, None)
        if index is None:
            raise KeyError(f"PreviousPrimitive: {self.index_key!r} missing (put it after the shield's MaskedArgmax)")
        next_tensordict.set(self.out_key, _one_hot(index, self.num_actions))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.index_key not in observation_spec.keys(True):
            raise KeyError(f"PreviousPrimitive: {self.index_key!r} is not in the env's observation spec "
                           "(put it after the shield's MaskedArgmax)")
        observation_spec[self.out_key] = Bounded(0.0, 1.0, (*observation_spec.shape, self.num_actions),
                                                 dtype=torch.float32, device=observation_spec.device)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(num_actions={self.num_actions})"


def previous_primitive_from_transitions(data: TensorDict, num_actions: int = 8) -> TensorDict:
    """``previous_primitive`` and ``("next", "previous_primitive")`` for stored transitions that lack them (demos
    collected before the key existed), in place.

    Rows must be in time order within each episode (what ``recipes/collect_expert.py`` writes); an episode starts
    where ``episode`` changes (or, without that key, after a row whose ``("next", "done")`` is set). The executed
    primitive of a row is the shield's choice rebuilt from the stored preference ``action`` and ``action_mask``:
    the masked argmax (a tie the shield broke by margin, which is not stored, goes to the lowest index)."""
    for key in ("action", "action_mask"):
        if key not in data.keys():
            raise KeyError(f"previous_primitive_from_transitions: the transitions have no {key!r} entry")
    if data.batch_dims != 1:
        raise ValueError(f"previous_primitive_from_transitions: flat transitions expected, got batch "
                         f"{tuple(data.batch_size)}")
    action, mask = data["action"], data["action_mask"]
    if action.shape[-1] != num_actions or mask.shape != action.shape:
        raise ValueError(f"previous_primitive_from_transitions: 'action' {tuple(action.shape)} and 'action_mask' "
                         f"{tuple(mask.shape)} must both end in {num_actions}")
    executed = action.float().masked_fill(~mask.bool(), float("-inf")).argmax(-1, keepdim=True)
    first = episode_starts(data)  # rows that start an episode
    previous = torch.cat([torch.full((1, 1), -1, dtype=torch.int64), executed[:-1]])
    previous[first] = -1
    data.set(PREVIOUS_PRIMITIVE_KEY, _one_hot(previous, num_actions))
    data.set(("next", PREVIOUS_PRIMITIVE_KEY), _one_hot(executed, num_actions))
    return data


def _history_length(length: int, who: str) -> int:
    if isinstance(length, bool) or not isinstance(length, int) or length < 2:
        raise ValueError(f"{who}: the history length must be an int >= 2 (1 is previous_primitive itself), "
                         f"got {length!r}")
    return length


def make_primitive_history(length: int, num_actions: int = 8) -> CatFrames:
    """-> ``primitive_history`` (..., length * num_actions): the last ``length`` ``previous_primitive`` one-hots,
    oldest first, zeros before the episode's first step (torchrl's ``CatFrames``, which resets per env on
    ``_reset``). Put it after :class:`PreviousPrimitive`."""
    _history_length(length, "make_primitive_history")
    return CatFrames(N=length, dim=-1, in_keys=[PREVIOUS_PRIMITIVE_KEY], out_keys=[PRIMITIVE_HISTORY_KEY],
                     padding="constant", padding_value=0.0)


def episode_starts(data: TensorDict) -> torch.Tensor:
    """Which rows (n,) of stored transitions start an episode: where ``episode`` changes, or, without that key,
    after a row whose ``("next", "done")`` is set. Rows must be in time order within each episode."""
    n = data.shape[0]
    first = torch.ones(n, dtype=torch.bool)
    if "episode" in data.keys():
        ep = data["episode"].reshape(n)
        first[1:] = ep[1:] != ep[:-1]
    else:
        first[1:] = data["next", "done"].reshape(n)[:-1].bool()
    return first


def primitive_history_from_transitions(data: TensorDict, length: int, num_actions: int = 8) -> TensorDict:
    """``primitive_history`` and ``("next", "primitive_history")`` for stored transitions, in place, from their
    ``previous_primitive`` and ``next/previous_primitive``: what
    :func:`make_primitive_history` would have written. Rows in time order within each episode, as for
    :func:`previous_primitive_from_transitions`."""
    _history_length(length, "primitive_history_from_transitions")
    if PREVIOUS_PRIMITIVE_KEY not in data.keys():
        raise KeyError(f"primitive_history_from_transitions: the transitions have no {PREVIOUS_PRIMITIVE_KEY!r} "
                       "entry (previous_primitive_from_transitions rebuilds it)")
    if data.batch_dims != 1:
        raise ValueError(f"primitive_history_from_transitions: flat transitions expected, got batch "
                         f"{tuple(data.batch_size)}")
    prev = data[PREVIOUS_PRIMITIVE_KEY].float()
    if prev.shape[-1] != num_actions:
        raise ValueError(f"primitive_history_from_transitions: {PREVIOUS_PRIMITIVE_KEY!r} has shape "
                         f"{tuple(prev.shape)}, expected (..., {num_actions})")
    n = prev.shape[0]
    rows = torch.arange(n)
    start = torch.cummax(torch.where(episode_starts(data), rows, torch.zeros_like(rows)), 0).values
    age = rows - start  # steps since the episode's first row
    nxt = data.get(("next", PREVIOUS_PRIMITIVE_KEY), None)
    if nxt is None:
        raise KeyError(f"primitive_history_from_transitions: the transitions have no "
                       f"('next', {PREVIOUS_PRIMITIVE_KEY!r}) entry")
    # this row's window, oldest first; the next row's is the same window one step on, ending in next's one-hot
    window = [prev[(rows - lag).clamp(min=0)] * (age >= lag).float()[:, None] for lag in range(length - 1, -1, -1)]
    data.set(PRIMITIVE_HISTORY_KEY, torch.cat(window, -1))
    data.set(("next", PRIMITIVE_HISTORY_KEY), torch.cat(window[1:] + [nxt.float()], -1))
    return data
