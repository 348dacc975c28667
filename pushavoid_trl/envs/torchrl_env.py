"""The orchard as a TorchRL env: a DMControlWrapper subclass around the composer environment.

torchrl's own wrapper accepts only ``dm_control.rl.control.Environment``; a composer env needs
``_check_kwargs`` and ``_set_seed`` overridden (composer seeds through ``env.random_state``). Composer's flat
observation names ("arm/camera/depth") become nested keys (("camera", "depth")), see docs/interfaces.md.
"""
from __future__ import annotations

import numpy as np
import torch
from dm_control import composer
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.libs.dm_control import DMControlWrapper

from pushavoid_trl.envs.orchard.scenarios import SCENARIOS
from pushavoid_trl.envs.orchard.task import HarvestTask, RewardConfig

CONTROL_TIMESTEP = 0.05
MAX_STEPS = 600


def _nest(name: str) -> tuple[str, str]:
    """'arm/camera/depth' -> ('camera', 'depth'): the owning entity and the observable."""
    parts = name.split("/")
    return parts[-2], parts[-1]


class OrchardEnv(DMControlWrapper):
    """TorchRL env of one :class:`HarvestTask`. Action: ``Categorical(8)`` primitive index."""

    def _check_kwargs(self, kwargs: dict):
        if "env" not in kwargs:
            raise TypeError("OrchardEnv needs the composer environment as `env`")
        if not isinstance(kwargs["env"], composer.Environment):
            raise TypeError(f"env must be a dm_control composer.Environment, got {type(kwargs['env']).__name__}")

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return None
        self._env.random_state.seed(seed)
        self.reset()

    def _make_specs(self, env) -> None:
        super()._make_specs(env)
        flat = self.observation_spec
        nested = Composite(shape=self.batch_size, device=self.device)
        self._key_map = {}
        for name, spec in flat.items():
            key = _nest(name)
            if spec.dtype == torch.bool:
                spec = Categorical(2, shape=spec.shape, dtype=torch.bool, device=self.device)
            nested[key] = spec
            self._key_map[name] = key
        self.observation_spec = nested
        self.action_spec = Categorical(8, shape=self.batch_size, dtype=torch.int64, device=self.device)
        self.reward_spec = Unbounded(shape=(*self.batch_size, 1), dtype=torch.float32, device=self.device)

    def read_reward(self, reward):
        return torch.tensor([float(reward)], dtype=torch.float32, device=self.device)

    def read_obs(self, observations: dict) -> dict:
        out: dict = {}
        for name, value in observations.items():
            group, leaf = self._key_map[name]
            spec = self.observation_spec[group, leaf]
            out.setdefault(group, {})[leaf] = spec.encode(np.asarray(value), ignore_device=True)
        return out

    def read_action(self, action):
        a = action.detach().cpu()
        if a.is_floating_point() or a.dtype == torch.bool:
            raise ValueError(f"action must be an integer primitive index in 0..7, got dtype {a.dtype}: {a.tolist()}")
        if a.numel() != 1:
            raise ValueError(f"action must be one primitive index (shape () or (1,)), got shape {tuple(a.shape)}")
        return a.reshape(()).numpy()

    def _output_transform(self, timestep_tuple):
        observation, reward, terminated, truncated, done, info = super()._output_transform(timestep_tuple)
        if done and bool(np.asarray(observation["info/diverged"]).any()):
            # a physics divergence is not a true terminal state: truncate, and keep info/diverged set
            terminated, truncated = False, True
        return observation, reward, terminated, truncated, done, info

    @property
    def task(self) -> HarvestTask:
        return self._env.task

    @property
    def physics(self):
        return self._env.physics

    @property
    def geom_classes(self) -> torch.Tensor:
        return torch.as_tensor(self.task.geom_classes)


def make_orchard_env(scenario: str = "random", seed: int = 0, max_steps: int = MAX_STEPS,
                     reward: dict | RewardConfig | None = None, device: str | torch.device = "cpu",
                     **task_overrides) -> OrchardEnv:
    """The raw orchard env (no perception, no shield): an ``EnvBase`` with ``Categorical(8)`` actions.

    ``task_overrides`` go to :class:`HarvestTask` (camera size, timesteps, thresholds); unknown names raise.
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; expected one of {SCENARIOS}")
    if not isinstance(max_steps, int) or max_steps <= 0:
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    if isinstance(reward, dict):
        reward = RewardConfig(**reward)
    try:
        task = HarvestTask(scenario=scenario, reward=reward, **task_overrides)
    except TypeError as e:
        raise ValueError(f"unknown env option in {sorted(task_overrides)}: {e}") from None
    env = composer.Environment(
        task,
        time_limit=(max_steps - 0.5) * task.control_timestep,
        random_state=seed,
        strip_singleton_obs_buffer_dim=True,
        raise_exception_on_physics_error=False,
    )
    return OrchardEnv(env=env, device=device)
