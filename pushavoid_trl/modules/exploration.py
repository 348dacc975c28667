"""Exploration that changes which primitive wins (issue 14).

Gaussian noise of sigma 0.1 on a tanh actor saturated near +-1 almost never changes the argmax, so the
executed primitive is nearly always the greedy one. ``PrimitiveSwitch`` wraps the usual noise module: with
probability ``epsilon`` per step it hands the winning preference to a random other (unmasked) primitive, so
the argmax differs from the greedy one on a controlled share of steps. It writes ``explore_switch`` (bool):
whether the executed argmax differs from the greedy (noise-free) one, which the recipe logs as
``train/explore_switch_frac``. torchrl's ``EGreedyModule`` does not fit: it resamples the whole action from
the spec (a random preference vector), losing the actor's ranking of the other primitives.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn


class PrimitiveSwitch(TensorDictModuleBase):
    """``noise`` then, with probability ``epsilon``, swap the top preference onto a random other primitive."""

    def __init__(self, noise: nn.Module, epsilon: float = 0.0, *, seed: int = 0, margin: float = 0.05,
                 action_key: str = "action", mask_key: str = "action_mask") -> None:
        super().__init__()
        if not 0.0 <= float(epsilon) <= 1.0:
            raise ValueError(f"algo.exploration.switch_eps={epsilon!r} must be in [0, 1]")
        self.noise, self.epsilon, self.margin = noise, float(epsilon), float(margin)
        self.action_key, self.mask_key = action_key, mask_key
        self.in_keys = list(dict.fromkeys([action_key, *getattr(noise, "in_keys", [])]))
        self.out_keys = list(dict.fromkeys([action_key, *getattr(noise, "out_keys", []), "explore_switch"]))
        self.seed, self.generator = int(seed), torch.Generator().manual_seed(int(seed))

    def __getstate__(self) -> dict:  # a torch.Generator does not pickle (collector workers): reseed there
        state = self.__dict__.copy()
        state["generator"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.generator = torch.Generator().manual_seed(self.seed)

    def step(self, frames: int = 1) -> None:  # anneals the wrapped noise, as before
        self.noise.step(frames)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        greedy = td.get(self.action_key).argmax(-1)
        td = self.noise(td)
        action = td.get(self.action_key).clone()
        flat = action.reshape(-1, action.shape[-1])
        g_flat = greedy.reshape(-1)
        n, k = flat.shape
        switch = torch.rand(n, generator=self.generator) < self.epsilon
        allowed = switch_targets(td, self.mask_key, g_flat, k)
        switch &= allowed.any(-1)
        if switch.any():
            rows = switch.nonzero().squeeze(-1)
            j = torch.multinomial(allowed[rows].float(), 1, generator=self.generator).squeeze(-1)
            swap_top(flat, rows, j, g_flat, self.margin)
        action = flat.reshape(action.shape)
        td.set(self.action_key, action)
        td.set("explore_switch", action.argmax(-1) != greedy)
        return td


def switch_targets(td: TensorDictBase, mask_key: str, greedy: torch.Tensor, k: int,
                   targets: tuple[int, ...] | None = None) -> torch.Tensor:
    """(n, k) bool: the primitives a switch may hand row ``i``'s top preference to: those of ``targets`` (default:
    all ``k``) that ``mask_key`` leaves feasible, when the td has it, and never the greedy one ``greedy[i]``."""
    n = greedy.numel()
    allowed = torch.zeros(n, k, dtype=torch.bool)
    allowed[:, list(range(k)) if targets is None else list(targets)] = True
    if mask_key in td.keys():
        allowed &= td.get(mask_key).reshape(n, k).bool()
    allowed[torch.arange(n), greedy] = False
    return allowed


def swap_top(flat: torch.Tensor, rows: torch.Tensor, j: torch.Tensor, greedy: torch.Tensor, margin: float) -> None:
    """In place: row ``rows[k]`` of the preferences ``flat`` (n, A) hands its top value to primitive ``j[k]``, and
    its greedy primitive drops to ``margin`` below it, so the argmax becomes ``j[k]`` and the rest keep their order."""
    top = flat[rows].max(-1).values
    old_j = flat[rows, j]
    flat[rows, j] = top
    flat[rows, greedy[rows]] = torch.minimum(old_j, top - margin).clamp_min(-1.0)
    flat[rows] = flat[rows].clamp(-1.0, 1.0)


class EpisodeSeededSwitch(TensorDictModuleBase):
    """``actor``, then ``PrimitiveSwitch``'s swap with probability ``epsilon``, each env of a batch drawing from
    its own generator, which :meth:`reseed` restarts when that env begins an episode.

    For a learner that drives its own demonstrations (``recipes/collect_expert.py labels=learner``): an episode's
    switches then depend on its own seed only, not on which batch slot ran it or on the episodes beside it.
    ``targets`` are the primitives a switch may hand the top to (default: the six Cartesian moves; a random 'open'
    would drop a carried fruit). ``explore_switch`` says which rows were switched.
    """

    def __init__(self, actor: nn.Module, epsilon: float, num_envs: int, *, margin: float = 0.05,
                 targets: tuple[int, ...] = (0, 1, 2, 3, 4, 5),
                 action_key: str = "action", mask_key: str = "action_mask") -> None:
        super().__init__()
        if isinstance(epsilon, bool) or not isinstance(epsilon, (int, float)) or not 0.0 <= float(epsilon) <= 1.0:
            raise ValueError(f"explore_eps={epsilon!r} must be a number in [0, 1]")
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        self.actor, self.epsilon, self.margin = actor, float(epsilon), float(margin)
        self.action_key, self.mask_key = action_key, mask_key
        self.in_keys = list(dict.fromkeys([*getattr(actor, "in_keys", []), mask_key]))
        self.out_keys = list(dict.fromkeys([*getattr(actor, "out_keys", [action_key]), "explore_switch"]))
        self.generators = [torch.Generator().manual_seed(i) for i in range(num_envs)]
        self.targets = tuple(int(t) for t in targets)
        if not self.targets:
            raise ValueError("EpisodeSeededSwitch: targets must name at least one primitive")

    def reseed(self, slot: int, seed: int) -> None:
        self.generators[slot].manual_seed(int(seed))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.actor(td)
        action = td.get(self.action_key)
        flat = action.reshape(-1, action.shape[-1]).clone()
        n, k = flat.shape
        if n != len(self.generators):
            raise ValueError(f"EpisodeSeededSwitch holds {len(self.generators)} generators, got a batch of {n} envs")
        greedy = flat.argmax(-1)
        allowed = switch_targets(td, self.mask_key, greedy, k, self.targets)
        draws = [(float(torch.rand((), generator=g)) < self.epsilon) for g in self.generators]
        rows = [i for i in range(n) if draws[i] and bool(allowed[i].any())]
        if rows:
            j = torch.stack([torch.multinomial(allowed[i].float(), 1, generator=self.generators[i])[0] for i in rows])
            swap_top(flat, torch.tensor(rows), j, greedy, self.margin)
        td.set(self.action_key, flat.reshape(action.shape))
        td.set("explore_switch", (flat.argmax(-1) != greedy).reshape(action.shape[:-1]))
        return td
