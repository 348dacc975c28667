"""Seeded random policies: the baseline for soak tests, fault tests and throughput benchmarks."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pushavoid_trl.modules.expert import preference_vector


class RandomPolicy(TensorDictModuleBase):
    """Uniform random actions from its own seeded generator (picklable, so it ships to Ray/worker processes).

    ``mode="index"`` writes a primitive index in ``[0, n)``; ``mode="preference"`` writes a preference vector
    in [-1, 1]^8 for the shielded pipeline; ``mode="one_hot"`` writes the preference vector of one uniform
    index in ``[0, n)`` (+1 there, -1 elsewhere): ``n=6`` is a random Cartesian step, the perturbation of a
    noise-injected expert collection (``recipes/collect_expert.py perturb_share=...``).
    """

    in_keys: list = []
    out_keys = ["action"]

    def __init__(self, mode: str = "index", n: int = 8, seed: int = 0):
        super().__init__()
        if mode not in ("index", "preference", "one_hot"):
            raise ValueError(f"mode must be 'index', 'preference' or 'one_hot', got {mode!r}")
        if not 1 <= int(n) <= 8:
            raise ValueError(f"n must lie in [1, 8] (the 8 primitives), got {n!r}")
        self.mode, self.n, self.seed = mode, n, seed
        self._gen = torch.Generator().manual_seed(seed)

    def manual_seed(self, seed: int) -> None:
        """Restart the draws from ``seed`` (e.g. per episode, so a resumed collection draws the same actions)."""
        self.seed = seed
        self._gen.manual_seed(seed)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if self.mode == "index":
            td.set("action", torch.randint(0, self.n, td.batch_size, generator=self._gen))
        elif self.mode == "one_hot":
            td.set("action", preference_vector(torch.randint(0, self.n, td.batch_size, generator=self._gen)))
        else:
            td.set("action", torch.rand((*td.batch_size, 8), generator=self._gen) * 2 - 1)
        return td
