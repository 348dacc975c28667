"""The orchard as a TorchRL env: a DMControlWrapper subclass around the composer environment.

torchrl's own wrapper accepts only ``dm_control.rl.control.Environment``; a composer env needs
``_check_kwargs`` and ``_set_seed`` overridden (composer seeds through ``env.random_state``). Composer's flat
observation names ("arm/camera/depth") become nested keys (("camera", "depth")), see docs/interfaces.md.
"""
from __future__ import annotations

import numpy as np
import torch
from dm_control import composer
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.libs.dm_control import DMControlWrapper

from pushavoid_trl.envs.orchard.entities import make_entities
from pushavoid_trl.envs.orchard.environment import FastSubstepEnvironment
from pushavoid_trl.envs.orchard.scenarios import check_scenario
from pushavoid_trl.envs.orchard.task import HarvestTask, RewardConfig
from pushavoid_trl.kinematics import OPEN

CONTROL_TIMESTEP = 0.05
MAX_STEPS = 600


def _nest(name: str) -> tuple[str, str]:
    """'arm/camera/depth' -> ('camera', 'depth'): the owning entity and the observable."""
    parts = name.split("/")
    return parts[-2], parts[-1]


def _integer_actions(action: torch.Tensor) -> torch.Tensor:
    """``action`` on the CPU, refused unless it holds integer primitive indices (one env's or a batch's)."""
    a = action.detach().cpu()
    if a.is_floating_point() or a.dtype == torch.bool:
        raise ValueError(f"action must be an integer primitive index in 0..7, got dtype {a.dtype}: {a.tolist()}")
    return a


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
        self.seed_scene(seed)
        self.reset()

    def seed_scene(self, seed: int) -> None:
        """Seed the scene's random state without resetting: the next reset draws seed ``seed``'s scene (``set_seed``
        resets at once, so a partial reset that follows it would draw a second scene)."""
        self._env.random_state.seed(int(seed))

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
        a = _integer_actions(action)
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


def orchard_base(env: EnvBase) -> EnvBase:
    """The env under every ``TransformedEnv`` layer of ``env`` (``env`` itself when it has none): the
    :class:`OrchardEnv` or :class:`BatchedOrchardEnv` whose task, physics and scene seeding privileged readers
    (the expert, the shield, diagnostics, seeding) use."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


CAMERA_OPTIONS = ("camera_width", "camera_height", "camera_backend", "camera_pitch_deg")  # make_entities' keywords


def make_orchard_env(scenario: str = "random", seed: int = 0, max_steps: int = MAX_STEPS,
                     reward: dict | RewardConfig | None = None, device: str | torch.device = "cpu",
                     **task_overrides) -> OrchardEnv:
    """The raw orchard env (no perception, no shield): an ``EnvBase`` with ``Categorical(8)`` actions.

    ``task_overrides`` go to :class:`HarvestTask` (timesteps, thresholds; unknown names raise), except the
    camera's (``camera_width``, ``camera_height``, ``camera_backend``, ``camera_pitch_deg``), which go to
    ``make_entities``: the entities are built here and handed to the task, as dm_control's manipulation tasks
    receive theirs.
    """
    check_scenario(scenario)
    if not isinstance(max_steps, int) or max_steps <= 0:
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    if isinstance(reward, dict):
        reward = RewardConfig(**reward)
    try:
        camera = {k: task_overrides.pop(k) for k in CAMERA_OPTIONS if k in task_overrides}
        task = HarvestTask(scenario=scenario, reward=reward, entities=make_entities(**camera), **task_overrides)
    except TypeError as e:
        raise ValueError(f"unknown env option in {sorted(task_overrides)}: {e}") from None
    env = FastSubstepEnvironment(
        task,
        time_limit=(max_steps - 0.5) * task.control_timestep,
        random_state=seed,
        strip_singleton_obs_buffer_dim=True,
        raise_exception_on_physics_error=False,
    )
    return OrchardEnv(env=env, device=device)


class BatchedOrchardEnv(EnvBase):
    """N orchard envs in one process, batch size ``(N,)``: the transforms above it (perception, map, render,
    proprio, shield) then run once over all N, and the arm primitives' IK is one batched pytorch-kinematics
    call per step. Env i is seeded ``seed + i``; episodes reset independently (``_reset`` mask).

    Hand-written rather than torchrl's ``SerialEnv``: SerialEnv steps each sub-env through its full
    ``step()`` (spec checks, shared-buffer copies: ~1 ms of plumbing per sub-env here), cannot solve the N
    IK problems in one call, and seeds sub-env i from a hash chain, not ``seed + i``.
    """

    def __init__(self, envs: list[OrchardEnv]):
        if not envs:
            raise ValueError("BatchedOrchardEnv needs at least one env")
        n = len(envs)
        super().__init__(device=envs[0].device, batch_size=torch.Size([n]))
        self.envs = list(envs)
        e0 = self.envs[0]
        self.full_observation_spec = e0.full_observation_spec.expand(n).clone()
        self.full_action_spec = e0.full_action_spec.expand(n).clone()
        self.full_reward_spec = e0.full_reward_spec.expand(n).clone()
        self.full_done_spec = e0.full_done_spec.expand(n).clone()
        # env i's latest observation: its reset's TensorDict, or row i of the last batched step
        self._last: list[TensorDictBase | int | None] = [None] * n
        self._last_step: TensorDictBase | None = None
        self._obs_names = dict(e0._key_map)  # composer observation name -> nested key

    @property
    def num_envs(self) -> int:
        return len(self.envs)

    @property
    def geom_classes(self) -> torch.Tensor:
        return self.envs[0].geom_classes  # one model topology for every scenario and seed

    @property
    def task(self) -> HarvestTask:
        """Env 0's task: the model, camera and settings every env of the batch shares."""
        return self.envs[0].task

    def seed_scene(self, i: int, seed: int) -> None:
        """Seed env ``i``'s scene without resetting it (:meth:`OrchardEnv.seed_scene`): its next partial reset
        draws seed ``seed``'s scene."""
        if not 0 <= int(i) < self.num_envs:
            raise IndexError(f"env index {i} out of range for num_envs={self.num_envs}")
        self.envs[int(i)].seed_scene(seed)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return None
        for i, env in enumerate(self.envs):
            env._set_seed(int(seed) + i)
        self._last = [None] * self.num_envs

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = None if mask is None else mask.reshape(self.num_envs, -1).any(-1).tolist()
        obs_keys = list(self.envs[0].full_observation_spec.keys(True, True))
        out = []
        for i, env in enumerate(self.envs):
            if mask is None or mask[i] or self._last[i] is None:
                self._last[i] = env._reset().select(*obs_keys)
            # an env that is not reset shows its latest observation; neither is done (a done env is reset)
            last = self._last[i]
            td = (self._last_step[last] if isinstance(last, int) else last).select(*obs_keys)
            for key, spec in self.envs[0].full_done_spec.items(True, True):
                td.set(key, spec.zero())
            out.append(td)
        return torch.stack(out, 0)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if action.shape[: 1] != (self.num_envs,):
            raise ValueError(f"action must have batch shape ({self.num_envs},), got shape {tuple(action.shape)}")
        # one validation and one conversion for the batch (per-row read_action costs ~5 us an env)
        a = _integer_actions(action)
        if a.numel() != self.num_envs:
            raise ValueError(f"action must be one primitive index per env (batch shape ({self.num_envs},)), "
                             f"got shape {tuple(a.shape)}")
        prims = a.reshape(-1).tolist()
        # one IK call for every env that moves its arm this step
        arm = [i for i, p in enumerate(prims) if 0 <= p < OPEN]
        if arm:
            reqs = [self.envs[i].task.ik_request(self.envs[i].physics, prims[i]) for i in arm]
            q = self.envs[0].task.kin.ik_step(torch.stack([r[0] for r in reqs]), torch.stack([r[1] for r in reqs]))
            for k, i in enumerate(arm):
                self.envs[i].task.set_ik_solution(q[k])
        # Each env's composer step, its outputs stacked per key into one batched TensorDict. Done by hand rather
        # than through each OrchardEnv's own ``_step``: that builds a TensorDict per env (spec encodes, nested
        # sets) only for them to be stacked again, ~0.25 ms per env-step (base env, 8 envs: 2.64 -> 2.39 ms).
        # The values are the same (the composer observations already have the specs' dtypes and shapes;
        # tests/test_batched_env.py checks the trajectories against single envs).
        obs: dict[str, list] = {name: [] for name in self._obs_names}
        reward, terminated, truncated = [], [], []
        for env, a in zip(self.envs, prims):
            o, r, term, trunc, _, _ = env._output_transform(env._env.step(a))
            for name in self._obs_names:
                obs[name].append(o[name])
            reward.append(r)
            terminated.append(term)
            truncated.append(trunc)
        out = {key: torch.from_numpy(np.stack(obs[name])) for name, key in self._obs_names.items()}
        out["reward"] = torch.tensor(reward, dtype=torch.float32)[:, None]
        out["terminated"] = torch.tensor(terminated)[:, None]
        out["truncated"] = torch.tensor(truncated)[:, None]
        out["done"] = out["terminated"] | out["truncated"]
        td = TensorDict(out, batch_size=self.batch_size, device=self.device)
        self._last_step = td
        self._last = list(range(self.num_envs))  # env i's latest observation is row i of this step
        return td

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self.envs:
            env.close()
        super().close()


def make_batched_orchard_env(num_envs: int, scenario: str = "random", seed: int = 0, **kwargs) -> BatchedOrchardEnv:
    """``num_envs`` raw orchard envs (env i: ``make_orchard_env(scenario, seed + i, **kwargs)``) in one process."""
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
    return BatchedOrchardEnv([make_orchard_env(scenario, seed + i, **kwargs) for i in range(num_envs)])
