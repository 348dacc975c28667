"""A seconds-fast stand-in for the orchard pipeline, with the same keys and specs.

``observation`` (425,) f32, ``action_mask`` (8,) bool, ``previous_primitive`` (8,) f32, outer ``action`` = preference vector
Bounded(-1, 1, (8,)) (or ``OneHot(8)`` for DQN), ``reward``, ``done``/``terminated``/``truncated``,
and the privileged ``info/harvested`` and ``info/rigid_contact`` flags the metrics read.

The task: the first 8 observation entries one-hot the "right" primitive; the other 417 are noise.
Executing it gives +1, anything else -0.05; three hits harvest the fruit (terminal). With the
shield on, the executed primitive is the masked argmax (the right one is always feasible) and a
masked raw argmax costs a mild penalty, like the real ``ActionShield``; with it off, executing a
masked primitive counts as a rigid contact. An expert (+1 on the right primitive, -1 elsewhere)
solves it, so BC has something to copy.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import (
    Binary,
    Bounded,
    Composite,
    LazyMemmapStorage,
    OneHot,
    TensorDictReplayBuffer,
    Unbounded,
)
from torchrl.envs import EnvBase

N_PRIMITIVES = 8


class ToyHarvestEnv(EnvBase):
    """Toy env; ``discrete=True`` gives DQN's OneHot(8) action instead of the preference vector."""

    def __init__(
        self,
        obs_dim: int = 425,
        max_steps: int = 8,
        hits_to_harvest: int = 3,
        discrete: bool = False,
        shield: bool = True,
        feasible_p: float = 0.6,
        seed: int = 0,
    ) -> None:
        super().__init__(device="cpu", batch_size=torch.Size([]))
        self.obs_dim = obs_dim
        self.max_steps = max_steps
        self.hits_to_harvest = hits_to_harvest
        self.discrete = discrete
        self.shield = shield
        self.feasible_p = feasible_p
        self.observation_spec = Composite(
            observation=Unbounded((obs_dim,), dtype=torch.float32),
            action_mask=Binary(n=N_PRIMITIVES, dtype=torch.bool),
            previous_primitive=Bounded(0.0, 1.0, (N_PRIMITIVES,)),
            info=Composite(
                harvested=Binary(n=1, dtype=torch.bool),
                rigid_contact=Binary(n=1, dtype=torch.bool),
            ),
        )
        if discrete:
            self.action_spec = OneHot(N_PRIMITIVES)
        else:
            self.action_spec = Bounded(-1.0, 1.0, (N_PRIMITIVES,))
        self.reward_spec = Unbounded((1,))
        self.done_spec = Composite(
            done=Binary(n=1, dtype=torch.bool),
            terminated=Binary(n=1, dtype=torch.bool),
            truncated=Binary(n=1, dtype=torch.bool),
        )
        self._rng = torch.Generator().manual_seed(seed)
        self._target = 0
        self._mask = torch.ones(N_PRIMITIVES, dtype=torch.bool)
        self._t = 0
        self._hits = 0

    def _set_seed(self, seed: int | None) -> None:
        self._rng = torch.Generator().manual_seed(0 if seed is None else int(seed))

    def _draw(self) -> TensorDict:
        self._target = int(torch.randint(N_PRIMITIVES, (), generator=self._rng))
        mask = torch.rand(N_PRIMITIVES, generator=self._rng) < self.feasible_p
        mask[self._target] = True
        self._mask = mask
        obs = 0.1 * torch.randn(self.obs_dim, generator=self._rng)
        obs[:N_PRIMITIVES] = 0.0
        obs[self._target] = 1.0
        return TensorDict(observation=obs, action_mask=mask.clone())

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        self._t = 0
        self._hits = 0
        out = self._draw()
        out["previous_primitive"] = torch.zeros(N_PRIMITIVES)
        out["info"] = TensorDict(
            harvested=torch.zeros(1, dtype=torch.bool), rigid_contact=torch.zeros(1, dtype=torch.bool)
        )
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        reward = 0.0
        if self.discrete:
            executed = int(action.float().argmax(-1))
        else:
            raw = int(action.argmax(-1))
            if self.shield:
                executed = int(action.masked_fill(~self._mask, float("-inf")).argmax(-1))
                if raw != executed:
                    reward -= 0.1
            else:
                executed = raw
        rigid = not bool(self._mask[executed])
        if executed == self._target:
            reward += 1.0
            self._hits += 1
        else:
            reward -= 0.05
        self._t += 1
        harvested = self._hits >= self.hits_to_harvest
        truncated = (not harvested) and self._t >= self.max_steps
        out = self._draw()
        out["previous_primitive"] = torch.eye(N_PRIMITIVES)[executed]
        out["reward"] = torch.tensor([reward], dtype=torch.float32)
        out["terminated"] = torch.tensor([harvested])
        out["truncated"] = torch.tensor([truncated])
        out["done"] = torch.tensor([harvested or truncated])
        out["info"] = TensorDict(harvested=torch.tensor([harvested]), rigid_contact=torch.tensor([rigid]))
        return out


def make_toy_env(cfg: Any) -> ToyHarvestEnv:
    """Env factory with the recipe's contract: one config mapping in, an ``EnvBase`` out."""
    kwargs = dict(cfg.get("kwargs", {}) or {})
    return ToyHarvestEnv(
        obs_dim=int(kwargs.get("obs_dim", 425)),
        max_steps=int(cfg.get("max_steps", 8)),
        discrete=cfg.get("action_space", "continuous") == "discrete",
        shield=bool(cfg.get("shield", True)),
        seed=int(cfg.get("seed", 0)),
    )


def expert_action(observation: torch.Tensor) -> torch.Tensor:
    """+1 on the right primitive, -1 elsewhere: the format the real push-and-grasp expert emits."""
    idx = observation[..., :N_PRIMITIVES].argmax(-1, keepdim=True)
    return torch.full_like(observation[..., :N_PRIMITIVES], -1.0).scatter_(-1, idx, 1.0)


def write_expert_buffer(path: str | Path, n_frames: int = 256, seed: int = 0, obs_dim: int = 425) -> Path:
    """Roll the expert in the toy env and save a ``TensorDictReplayBuffer`` with ``dumps``."""
    env = ToyHarvestEnv(obs_dim=obs_dim, seed=seed)

    def policy(td: TensorDictBase) -> TensorDictBase:
        td["action"] = expert_action(td["observation"])
        return td

    data = env.rollout(n_frames, policy, break_when_any_done=False)
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(n_frames))
    rb.extend(data.exclude("info", ("next", "info")))
    path = Path(path)
    rb.dumps(path)
    return path


CONF_DIR = Path(__file__).resolve().parents[1] / "recipes" / "conf"


def toy_overrides(algo: str, run_dir: str | Path, expert_path: str | Path | None = None) -> list[str]:
    """Hydra overrides that point ``recipes/train.py`` at this toy env with the smoke preset."""
    out = [
        f"algo={algo}",
        "preset=smoke",
        "env.factory=tests.toy_env.make_toy_env",
        "env.max_steps=8",
        f"run_dir={run_dir}",
        "progress=false",
        "num_threads=1",  # tiny nets on a shared 2-core box: threads only contend
        "env.collision_key=[info,rigid_contact]",  # the toy env's only collision flag (per step)
    ]
    from pushavoid_trl.algorithms import get_algorithm

    if get_algorithm(algo).uses_expert:  # ae_td3, bc
        out += [f"algo.bc.expert_path={expert_path}", "algo.bc.pretrain_steps=20"]
    return out


def compose(overrides: list[str]):
    """Compose the recipe config in-process (what ``@hydra.main`` would build from the CLI)."""
    from hydra import compose as _compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return _compose("config", overrides=overrides)
