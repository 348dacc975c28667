"""Seeded random policies: the baseline for soak tests, fault tests and throughput benchmarks."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase


class RandomPolicy(TensorDictModuleBase):
    """Uniform random actions from its own seeded generator (picklable, so it ships to Ray/worker processes).

    ``mode="index"`` writes a primitive index in ``[0, n)``; ``mode="preference"`` writes a preference vector
    in [-1, 1]^8 for the shielded pipeline.
    """

    in_keys: list = []
    out_keys = ["action"]

    def __init__(self, mode: str = "index", n: int = 8, seed: int = 0):
        super().__init__()
        if mode not in ("index", "preference"):
            raise ValueError(f"mode must be 'index' or 'preference', got {mode!r}")
        self.mode, self.n, self.seed = mode, n, seed
        self._gen = torch.Generator().manual_seed(seed)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if self.mode == "index":
            td.set("action", torch.randint(0, self.n, td.batch_size, generator=self._gen))
        else:
            td.set("action", torch.rand((*td.batch_size, 8), generator=self._gen) * 2 - 1)
        return td
