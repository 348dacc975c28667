"""Seeded test policies that exercise the shield: random, yet reaching into the canopy."""
from __future__ import annotations

import torch


class FruitSeekingRandomPreferences:
    """Seeded uniform preferences in [-1, 1]^8, biased by +-``bias`` towards the fruit on each axis (privileged
    ``info/fruit_pos``): a random policy that actually reaches into the canopy, where pure noise rarely leaves
    the observation pose and so could never touch a branch."""

    def __init__(self, seed: int, bias: float = 0.5) -> None:
        self.gen, self.bias = torch.Generator().manual_seed(seed), bias

    def __call__(self, td):
        p = torch.rand(8, generator=self.gen) * 2 - 1
        d = td["info", "fruit_pos"] - td["arm", "ee_pos"]
        p[:6] += self.bias * torch.stack([d[0], -d[0], d[1], -d[1], d[2], -d[2]]).sign()
        td["action"] = p.clamp(-1, 1)
        return td
