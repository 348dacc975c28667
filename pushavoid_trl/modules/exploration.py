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
        allowed = torch.ones(n, k, dtype=torch.bool)
        if self.mask_key in td.keys():
            allowed = td.get(self.mask_key).reshape(n, k).bool().clone()
        allowed[torch.arange(n), g_flat] = False
        switch &= allowed.any(-1)
        if switch.any():
            rows = switch.nonzero().squeeze(-1)
            weights = allowed[rows].float()
            j = torch.multinomial(weights, 1, generator=self.generator).squeeze(-1)
            top = flat[rows].max(-1).values
            old_j = flat[rows, j]
            flat[rows, j] = top
            flat[rows, g_flat[rows]] = torch.minimum(old_j, top - self.margin).clamp_min(-1.0)
            flat[rows] = flat[rows].clamp(-1.0, 1.0)
        action = flat.reshape(action.shape)
        td.set(self.action_key, action)
        td.set("explore_switch", action.argmax(-1) != greedy)
        return td
