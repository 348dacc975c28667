"""Factories for ``recipes/train.py``, laid out like torchrl's sota-implementations: one ``make_*`` per piece,
built from torchrl classes and sized from the Hydra config. The per-algorithm parts (agent, loss, optimisers,
update) are in the registry ``pushavoid_trl.algorithms``, checkpoints in ``pushavoid_trl.checkpoint``.

``env.factory`` is a dotted path to a callable taking one mapping (the ``env`` node plus ``seed``, ``scenario``,
``shield``, ``action_space``) and returning an ``EnvBase`` with ``observation`` (425,), ``action`` and, when
shielded, ``action_mask`` (8,): the contract of docs/readme/agents.md.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torch import nn
from torch.optim.lr_scheduler import ReduceLROnPlateau
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.envs import (Compose, EnvBase, ExcludeTransform, ExplorationType, InitTracker, ParallelEnv, RewardSum,
                          StepCounter, TransformedEnv, set_exploration_type)
from torchrl.record.loggers import Logger, get_logger
from torchrl.weight_update import SharedMemWeightSyncScheme

from pushavoid_trl.algorithms import LEARNED, ConfigError, get_algorithm
from pushavoid_trl.algorithms.ae_td3 import check_bc_config
from pushavoid_trl.algorithms.base import check_positive
from pushavoid_trl.algorithms.td3 import cage_sensor, primitive_history_length, reads_cage_sensor
from pushavoid_trl.distributed import ray_init_config
from pushavoid_trl.evaluation.metrics import episode_any
from pushavoid_trl.evaluation.seeding import seed_pipeline
from pushavoid_trl.pipeline import REPLAY_EXCLUDED_KEYS, ROLLOUT_EXCLUDED_KEYS
from pushavoid_trl.transforms import ExcludeSubtrees
from pushavoid_trl.transforms.cage_sensor import cage_sensor_option

ALGOS = LEARNED
COLLECTORS = ("single", "multi", "ray")
LOGGERS = ("csv", "tensorboard", "none")
STORAGES = ("memmap", "tensor")


# --------------------------------------------------------------------------------------------
# config checks: everything that can be wrong is caught before the first env is built
# --------------------------------------------------------------------------------------------
def validate_config(cfg: DictConfig) -> None:
    """Fail at start, naming the offending key. Unknown keys are rejected by Hydra's struct mode."""
    if cfg.algo.name not in ALGOS:
        raise ConfigError(f"algo.name={cfg.algo.name!r} is not one of {ALGOS}")
    for key in ("optim.batch_size", "buffer.size", "train.frames_per_batch", "env.max_steps"):
        check_positive(cfg, key)
    for key in ("train.init_random_frames", "eval.episodes", "eval.interval_frames",
                "checkpoint.interval_frames", "algo.actor_delay"):
        if OmegaConf.select(cfg, key, default=None) is not None:
            check_positive(cfg, key, allow_zero=key != "algo.actor_delay")
    check_positive(cfg, "optim.lr", integer=False)
    check_positive(cfg, "train.utd_ratio", integer=False)
    if not 0.0 < cfg.optim.gamma <= 1.0:
        raise ConfigError(f"optim.gamma must be in (0, 1], got {cfg.optim.gamma!r}")
    if not 0.0 < cfg.optim.tau <= 1.0:
        raise ConfigError(f"optim.tau must be in (0, 1], got {cfg.optim.tau!r}")
    if cfg.train.total_frames <= 0 and cfg.train.total_episodes <= 0:
        raise ConfigError("train.total_frames and train.total_episodes are both <= 0: nothing to train")
    if cfg.buffer.size < cfg.optim.batch_size:
        raise ConfigError(f"buffer.size={cfg.buffer.size} is smaller than optim.batch_size={cfg.optim.batch_size}")
    if cfg.buffer.storage not in STORAGES:
        raise ConfigError(f"buffer.storage={cfg.buffer.storage!r} is not one of {STORAGES}")
    if cfg.collector.type not in COLLECTORS:
        raise ConfigError(f"collector.type={cfg.collector.type!r} is not one of {COLLECTORS}")
    check_positive(cfg, "collector.num_workers")
    check_positive(cfg, "collector.envs_per_worker")
    if cfg.logger.backend not in LOGGERS:
        raise ConfigError(f"logger.backend={cfg.logger.backend!r} is not one of {LOGGERS}")
    if cfg.logger.backend == "tensorboard" and importlib.util.find_spec("tensorboard") is None:
        raise ConfigError("logger.backend='tensorboard' needs the tensorboard package (not installed); use csv")
    if get_algorithm(cfg.algo.name).uses_expert:
        check_bc_config(cfg)  # algo.bc.* and the demo paths
    primitive_history_length(cfg)  # algo.primitive_history, and that it has the previous primitive to stack
    resolve_factory(cfg.env.factory)


def resolve_factory(path: str) -> Callable[..., EnvBase]:
    """Import ``env.factory`` ("package.module.callable"), naming the key if it cannot."""
    module_name, _, attr = str(path).rpartition(".")
    try:
        module = importlib.import_module(module_name)
        factory = getattr(module, attr)
    except (ImportError, AttributeError, ValueError) as err:
        raise ConfigError(f"env.factory={path!r} cannot be imported: {err}") from err
    if not callable(factory):
        raise ConfigError(f"env.factory={path!r} is not callable")
    return factory


def seed_everything(seed: int) -> None:
    """Seed every generator the recipe uses (python, numpy, torch)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# --------------------------------------------------------------------------------------------
# env
# --------------------------------------------------------------------------------------------
def env_config(cfg: DictConfig, seed: int) -> dict[str, Any]:
    """The one mapping the env factory receives: the ``env`` node plus what the algo decides."""
    env_cfg = OmegaConf.to_container(cfg.env, resolve=True)
    env_cfg.update(
        seed=int(seed),
        scenario=str(cfg.scenario.name),
        shield=bool(cfg.algo.shield),
        action_space=str(cfg.algo.action_space),
    )
    history = primitive_history_length(cfg)
    if history > 1:  # the actor reads the last K executed primitives: the pipeline writes them
        env_cfg["kwargs"] = {**(env_cfg.get("kwargs") or {}), "primitive_history": history}
    if reads_cage_sensor(cfg):  # the actor reads the oracle cage sensor: the pipeline writes it
        env_cfg["kwargs"] = {**(env_cfg.get("kwargs") or {}), "cage_sensor": cage_sensor_option(cage_sensor(cfg))}
    return env_cfg


def make_env(env_cfg: dict[str, Any], rollout: bool = False) -> EnvBase:
    """Build one env from the factory and add the bookkeeping transforms it may lack (module-level and fed a plain
    dict, so that ``ParallelEnv``/``MultiSyncCollector`` can pickle it). ``rollout``: a collector's env, without
    ``pipeline.ROLLOUT_EXCLUDED_KEYS`` (camera frames, the map: their transforms keep that state, and a collected
    batch would otherwise carry 2.8 MB of map a frame, ~10 GB peak RSS in a run)."""
    env = resolve_factory(env_cfg["factory"])(OmegaConf.create(env_cfg))
    keys = set(env.observation_spec.keys(True, True))
    transforms = []
    if "step_count" not in keys:
        transforms.append(StepCounter(max_steps=int(env_cfg["max_steps"])))
    if "episode_reward" not in keys:
        transforms.append(RewardSum())
    if "is_init" not in keys:
        transforms.append(InitTracker())  # the OU noise resets on it
    drop = [k for k in ROLLOUT_EXCLUDED_KEYS if rollout and any(isinstance(x, tuple) and x[0] == k for x in keys)]
    transforms += [ExcludeSubtrees(*drop)] if drop else []
    if transforms:
        env = TransformedEnv(env, Compose(*transforms))
    env.set_seed(int(env_cfg["seed"]))
    return env


def make_env_fn(cfg: DictConfig, seed: int) -> Callable[[], EnvBase]:
    """A picklable zero-argument constructor of a collector's env (one env, a batched one, or a
    ``ParallelEnv`` of several), without the subtrees a rollout need not carry (``make_env(rollout=True)``)."""
    n = int(cfg.collector.envs_per_worker)
    if n == 1:
        return functools.partial(make_env, env_config(cfg, seed), rollout=True)
    if getattr(resolve_factory(str(cfg.env.factory)), "supports_num_envs", False):
        # the orchard pipeline batches its n envs in this process (env i seeded seed + i)
        return functools.partial(make_env, {**env_config(cfg, seed), "num_envs": n}, rollout=True)
    return functools.partial(_make_parallel_env, [env_config(cfg, seed + i) for i in range(n)])


def _make_parallel_env(env_cfgs: list[dict[str, Any]]) -> EnvBase:
    return ParallelEnv(len(env_cfgs), [functools.partial(make_env, c, rollout=True) for c in env_cfgs], mp_start_method="spawn")


# --------------------------------------------------------------------------------------------
# data, collection, logs
# --------------------------------------------------------------------------------------------
def excluded_keys(cfg: DictConfig) -> list[Any]:
    """Subtrees never stored: ``pipeline.REPLAY_EXCLUDED_KEYS`` (camera, map, privileged info, the shield's
    bookkeeping, ...) plus any ``buffer.exclude`` names, at the root and under ``next``."""
    keys = list(dict.fromkeys([*REPLAY_EXCLUDED_KEYS, *(str(k) for k in cfg.buffer.exclude)]))
    return [*keys, *[("next", k) for k in keys]]


def make_replay_buffer(cfg: DictConfig, *, size: int | None = None, seed: int | None = None) -> TensorDictReplayBuffer:
    """Uniform replay on a lazy memmap (or RAM) storage; the exclusion runs on ``extend``."""
    size = int(cfg.buffer.size if size is None else size)
    if cfg.buffer.storage == "memmap":
        storage = LazyMemmapStorage(size, scratch_dir=cfg.buffer.scratch_dir)
    else:
        storage = LazyTensorStorage(size)
    gen = torch.Generator().manual_seed(int(cfg.seed if seed is None else seed))
    return TensorDictReplayBuffer(
        storage=storage,
        sampler=RandomSampler(),
        batch_size=int(cfg.optim.batch_size),
        transform=ExcludeTransform(*excluded_keys(cfg), inverse=True),
        generator=gen,
    )


def make_collector(cfg: DictConfig, policy: nn.Module, *, seed: int, total_frames: int,
                   init_random_frames: int) -> Collector | MultiSyncCollector:
    """``Collector`` over one env, ``MultiSyncCollector`` over ``collector.num_workers`` workers, or Ray."""
    common = dict(
        frames_per_batch=int(cfg.train.frames_per_batch),
        total_frames=int(total_frames),
        init_random_frames=int(init_random_frames),
        device=cfg.device,
        storing_device="cpu",
        exploration_type=ExplorationType.RANDOM,
    )
    if cfg.collector.type == "single":
        collector = Collector(make_env_fn(cfg, seed), policy, **common)
    elif cfg.collector.type == "ray":
        return make_ray_collector(cfg, policy, seed=seed, **common)
    else:
        fns = [make_env_fn(cfg, seed + 1000 * i) for i in range(int(cfg.collector.num_workers))]
        # atomic: workers act on a private copy refreshed by update_policy_weights_() (torchrl 0.16 default)
        schemes = {"policy": SharedMemWeightSyncScheme(atomic=True)}
        collector = MultiSyncCollector(fns, policy, weight_sync_schemes=schemes, **common)
    # seeds the envs and, in worker processes, torch/numpy (random warm-up and exploration noise)
    collector.set_seed(seed)
    return collector


def make_ray_collector(cfg: DictConfig, policy: nn.Module, *, seed: int, **common) -> Collector:
    """torchrl's ``RayCollector``: ``collector.num_workers`` Ray actors, each a ``Collector`` over its env(s).
    ``collector.address`` null starts a local Ray instance; otherwise it joins that cluster."""
    try:
        import ray  # noqa: F401
        from torchrl.collectors.distributed import RayCollector
    except ImportError as err:
        raise ConfigError(f"collector.type='ray' needs ray (pip install -e .[distributed]): {err}") from err
    n = int(cfg.collector.num_workers)
    # py_modules ships pushavoid_trl, the recipes and the env factory's package to the workers
    init = ray_init_config(n, cfg.collector.get("address"), ("recipes", str(cfg.env.factory)))
    fns = [make_env_fn(cfg, seed + 1000 * i) for i in range(n)]
    common = {k: v for k, v in common.items() if k not in ("device", "storing_device")}
    return RayCollector(fns, policy, num_collectors=n, ray_init_config=init,
                        remote_configs={"num_cpus": float(cfg.collector.get("num_cpus_per_worker", 1))},
                        sync=True, **common)


def make_logger(cfg: DictConfig, run_dir: Path) -> Logger | None:
    """torchrl logger under ``<run_dir>/logs``: CSV by default, tensorboard when asked."""
    if cfg.logger.backend == "none":
        return None
    return get_logger(cfg.logger.backend, logger_name=str(run_dir / "logs"), experiment_name=str(cfg.logger.exp_name))


def make_scheduler(cfg: DictConfig, optimizers: dict[str, torch.optim.Optimizer]) -> dict[str, ReduceLROnPlateau]:
    """ReduceLROnPlateau on the evaluation success rate (mode max) for actor and critic."""
    s = cfg.optim.scheduler
    return {
        k: ReduceLROnPlateau(opt, mode="max", factor=s.factor, patience=s.patience, min_lr=s.min_lr)
        for k, opt in optimizers.items()
        if k != "alpha"
    }


# --------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------
def _flag(td: TensorDictBase, key: list[str] | tuple[str, ...]) -> torch.Tensor | None:
    value = td.get(("next", *key), default=None)
    return None if value is None else value.reshape(*td.shape, -1).any(-1)


def episode_stats(batch: TensorDictBase, cfg: DictConfig) -> dict[str, list[float]]:
    """Return, success and collision of the episodes that ended inside a collected batch."""
    done = batch.get(("next", "done")).reshape(batch.shape)
    stats: dict[str, list[float]] = {"return": [], "success": [], "collision": [], "length": []}
    if not done.any():
        return stats
    stats["return"] = batch.get(("next", "episode_reward")).reshape(batch.shape)[done].tolist()
    stats["length"] = batch.get(("next", "step_count")).reshape(batch.shape)[done].float().tolist()
    traj = batch.get(("collector", "traj_ids"), default=None)
    for name, key in (("success", cfg.env.success_key), ("collision", cfg.env.collision_key)):
        flag = _flag(batch, list(key))
        if flag is not None:  # any step of the episode, not only its last one
            stats[name] = episode_any(flag, done, traj).float().tolist()
    return stats


@torch.no_grad()
def evaluate(cfg: DictConfig, env: EnvBase, policy: nn.Module) -> dict[str, float]:
    """Deterministic policy on ``eval.episodes`` held-out seeds (the same seeds every time)."""
    base = int(cfg.seed) + int(cfg.eval.seed_offset)
    returns, successes, collisions, lengths = [], [], [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for i in range(int(cfg.eval.episodes)):
            seed_pipeline(env, base + i)  # the scene and the detector/map noise: the same trial every time
            td = env.rollout(int(cfg.env.max_steps), policy, break_when_any_done=True)
            returns.append(td.get(("next", "reward")).sum().item())
            lengths.append(float(td.shape[-1]))
            for out, key in ((successes, cfg.env.success_key), (collisions, cfg.env.collision_key)):
                flag = _flag(td, list(key))
                out.append(float(flag.any()) if flag is not None else float("nan"))
    mean = lambda xs: float(np.mean(xs)) if xs else float("nan")  # noqa: E731
    return {"return": mean(returns), "success": mean(successes), "collision": mean(collisions),
            "length": mean(lengths)}
