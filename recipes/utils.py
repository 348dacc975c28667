"""Factories for ``recipes/train.py``, laid out like torchrl's sota-implementations: one ``make_*``
per piece, each built from torchrl classes and sized from the Hydra config, plus checkpointing.

The env factory is pluggable: ``env.factory`` is a dotted path to a callable that takes one
mapping (the ``env`` config node plus ``seed``, ``scenario``, ``shield``, ``action_space``) and
returns a TorchRL ``EnvBase`` with ``observation`` (425,), ``action`` and, when shielded,
``action_mask`` (8,). See docs/readme/agents.md for the contract.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import json
import os
import random
import shutil
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torch.optim.lr_scheduler import ReduceLROnPlateau
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    TensorDictReplayBuffer,
)
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.envs import (
    Compose,
    EnvBase,
    ExcludeTransform,
    ExplorationType,
    InitTracker,
    ParallelEnv,
    RewardSum,
    StepCounter,
    TransformedEnv,
    set_exploration_type,
)
from torchrl.objectives import DDPGLoss, DQNLoss, LossModule, SACLoss, SoftUpdate, TD3Loss
from torchrl.record.loggers import Logger, get_logger
from torchrl.weight_update import SharedMemWeightSyncScheme

from pushavoid_trl.modules.models import (
    make_dqn_actor,
    make_egreedy,
    make_exploration,
    make_qvalue,
    make_sac_actor,
    make_td3_actor,
)
from pushavoid_trl.objectives import AETD3Loss

ALGOS = ("ae_td3", "td3", "ddpg", "sac", "dqn")
COLLECTORS = ("single", "multi", "ray")
LOGGERS = ("csv", "tensorboard", "none")
STORAGES = ("memmap", "tensor")


class ConfigError(ValueError):
    """A bad config value; the message names the key."""


# --------------------------------------------------------------------------------------------
# config checks: everything that can be wrong is caught before the first env is built
# --------------------------------------------------------------------------------------------
def _positive(cfg: DictConfig, key: str, *, allow_zero: bool = False, integer: bool = True) -> None:
    value = OmegaConf.select(cfg, key)
    ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type or value < 0 or (value == 0 and not allow_zero):
        kind = "integer" if integer else "number"
        bound = ">= 0" if allow_zero else "> 0"
        raise ConfigError(f"{key} must be a {kind} {bound}, got {value!r}")


def validate_config(cfg: DictConfig) -> None:
    """Fail at start, naming the offending key. Unknown keys are rejected by Hydra's struct mode."""
    if cfg.algo.name not in ALGOS:
        raise ConfigError(f"algo.name={cfg.algo.name!r} is not one of {ALGOS}")
    for key in ("optim.batch_size", "buffer.size", "train.frames_per_batch", "env.max_steps"):
        _positive(cfg, key)
    for key in ("train.init_random_frames", "eval.episodes", "eval.interval_frames",
                "checkpoint.interval_frames", "algo.actor_delay"):
        if OmegaConf.select(cfg, key, default=None) is not None:
            _positive(cfg, key, allow_zero=key != "algo.actor_delay")
    _positive(cfg, "optim.lr", integer=False)
    _positive(cfg, "train.utd_ratio", integer=False)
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
    _positive(cfg, "collector.num_workers")
    _positive(cfg, "collector.envs_per_worker")
    if cfg.logger.backend not in LOGGERS:
        raise ConfigError(f"logger.backend={cfg.logger.backend!r} is not one of {LOGGERS}")
    if cfg.logger.backend == "tensorboard" and importlib.util.find_spec("tensorboard") is None:
        raise ConfigError("logger.backend='tensorboard' needs the tensorboard package (not installed); use csv")
    if cfg.algo.name == "ae_td3":
        _positive(cfg, "algo.bc.pretrain_steps", allow_zero=True)
        _positive(cfg, "algo.bc.batch_size")
        if cfg.algo.bc.lambda_0 < 0 or cfg.algo.bc.decay < 0:
            raise ConfigError("algo.bc.lambda_0 and algo.bc.decay must be >= 0")
        path = cfg.algo.bc.expert_path
        if not path or not Path(str(path)).exists():
            raise ConfigError(
                f"algo.bc.expert_path={path!r} does not exist: ae_td3 needs an expert buffer "
                "(write one with recipes/collect_expert.py or point algo.bc.expert_path at it)"
            )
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


# --------------------------------------------------------------------------------------------
# seeding
# --------------------------------------------------------------------------------------------
def seed_everything(seed: int) -> None:
    """Seed every generator the recipe uses (python, numpy, torch)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])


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
    return env_cfg


def make_env(env_cfg: dict[str, Any]) -> EnvBase:
    """Build one env from the factory and add the bookkeeping transforms it may lack.

    Module-level and fed a plain dict so that ``ParallelEnv``/``MultiSyncCollector`` can pickle it.
    """
    env = resolve_factory(env_cfg["factory"])(OmegaConf.create(env_cfg))
    keys = set(env.observation_spec.keys(True, True))
    transforms = []
    if "step_count" not in keys:
        transforms.append(StepCounter(max_steps=int(env_cfg["max_steps"])))
    if "episode_reward" not in keys:
        transforms.append(RewardSum())
    if "is_init" not in keys:
        transforms.append(InitTracker())  # the OU noise resets on it
    if transforms:
        env = TransformedEnv(env, Compose(*transforms))
    env.set_seed(int(env_cfg["seed"]))
    return env


def make_env_fn(cfg: DictConfig, seed: int) -> Callable[[], EnvBase]:
    """A picklable zero-argument constructor (one env, or a ``ParallelEnv`` of several)."""
    n = int(cfg.collector.envs_per_worker)
    if n == 1:
        return functools.partial(make_env, env_config(cfg, seed))
    if getattr(resolve_factory(str(cfg.env.factory)), "supports_num_envs", False):
        # the orchard pipeline batches its n envs in this process (env i seeded seed + i)
        return functools.partial(make_env, {**env_config(cfg, seed), "num_envs": n})
    return functools.partial(_make_parallel_env, [env_config(cfg, seed + i) for i in range(n)])


def _make_parallel_env(env_cfgs: list[dict[str, Any]]) -> EnvBase:
    return ParallelEnv(len(env_cfgs), [functools.partial(make_env, c) for c in env_cfgs], mp_start_method="spawn")


# --------------------------------------------------------------------------------------------
# agent
# --------------------------------------------------------------------------------------------
@dataclass
class Agent:
    """What the loop needs: the network(s), the collection policy, the evaluation policy."""

    actor: nn.Module
    qvalue: nn.Module | None
    exploration_policy: nn.Module
    eval_policy: nn.Module
    exploration: nn.Module | None  # the annealed noise / epsilon module (has .step(frames))


def make_agent(cfg: DictConfig, env: EnvBase) -> Agent:
    """Actor/critic sized from ``model``; exploration from ``algo.exploration``."""
    obs_dim = env.observation_spec["observation"].shape[-1]
    spec = env.action_spec
    cells = list(cfg.model.num_cells)
    act = str(cfg.model.activation)
    name = cfg.algo.name
    if name == "dqn":
        mask_key = "action_mask" if cfg.algo.use_action_mask else None
        actor = make_dqn_actor(obs_dim, spec, cells, act, action_mask_key=mask_key)
        egreedy = make_egreedy(
            spec,
            eps_init=cfg.algo.exploration.eps_init,
            eps_end=cfg.algo.exploration.eps_end,
            annealing_num_steps=cfg.algo.exploration.annealing_frames,
            action_mask_key=mask_key,
        )
        return Agent(actor, None, TensorDictSequential(actor, egreedy), actor, egreedy)
    act_dim = spec.shape[-1]
    qvalue = make_qvalue(obs_dim, act_dim, cells, act)
    if name == "sac":
        actor = make_sac_actor(obs_dim, spec, cells, act)
        return Agent(actor, qvalue, actor, actor, None)
    actor = make_td3_actor(obs_dim, spec, cells, act)
    noise = make_exploration(
        cfg.algo.exploration.kind,
        spec,
        sigma_init=cfg.algo.exploration.sigma_init,
        sigma_end=cfg.algo.exploration.sigma_end,
        annealing_num_steps=cfg.algo.exploration.annealing_frames,
    )
    return Agent(actor, qvalue, TensorDictSequential(actor, noise), actor, noise)


def make_loss(cfg: DictConfig, agent: Agent, env: EnvBase) -> tuple[LossModule, SoftUpdate]:
    """The torchrl loss for ``algo.name`` and its soft target updater."""
    name = cfg.algo.name
    spec = env.action_spec
    if name in ("td3", "ae_td3"):
        kwargs = dict(
            action_spec=spec,
            num_qvalue_nets=2,
            policy_noise=cfg.algo.policy_noise,
            noise_clip=cfg.algo.noise_clip,
            loss_function=cfg.algo.loss_function,
        )
        if name == "ae_td3":
            loss = AETD3Loss(
                agent.actor, agent.qvalue, lambda_0=cfg.algo.bc.lambda_0, decay=cfg.algo.bc.decay, **kwargs
            )
        else:
            loss = TD3Loss(agent.actor, agent.qvalue, **kwargs)
    elif name == "ddpg":
        loss = DDPGLoss(agent.actor, agent.qvalue, loss_function=cfg.algo.loss_function, delay_actor=True)
    elif name == "sac":
        loss = SACLoss(
            agent.actor,
            agent.qvalue,
            num_qvalue_nets=2,
            loss_function=cfg.algo.loss_function,
            alpha_init=cfg.algo.alpha_init,
            action_spec=spec,
        )
    elif name == "dqn":
        loss = DQNLoss(
            agent.actor, loss_function=cfg.algo.loss_function, delay_value=True,
            double_dqn=cfg.algo.double_dqn, action_space=spec,
        )
    else:  # validate_config already refused it
        raise ConfigError(f"algo.name={name!r} is not one of {ALGOS}")
    loss.make_value_estimator(gamma=cfg.optim.gamma)
    return loss, SoftUpdate(loss, tau=cfg.optim.tau)


def _params(td: Any) -> list[nn.Parameter]:
    return [p for p in td.values(True, True) if isinstance(p, nn.Parameter)]


def make_optimizer(cfg: DictConfig, loss: LossModule) -> dict[str, torch.optim.Optimizer]:
    """One Adam per parameter group (actor / critic / alpha), as the torchrl recipes do."""
    lr, wd = cfg.optim.lr, cfg.optim.weight_decay
    name = cfg.algo.name
    if name == "dqn":
        return {"critic": torch.optim.Adam(_params(loss.value_network_params), lr=lr, weight_decay=wd)}
    critic = loss.value_network_params if name == "ddpg" else loss.qvalue_network_params
    opts = {
        "actor": torch.optim.Adam(_params(loss.actor_network_params), lr=lr, weight_decay=wd),
        "critic": torch.optim.Adam(_params(critic), lr=lr, weight_decay=wd),
    }
    if name == "sac":
        opts["alpha"] = torch.optim.Adam([loss.log_alpha], lr=cfg.algo.alpha_lr)
    return opts


def make_scheduler(cfg: DictConfig, optimizers: dict[str, torch.optim.Optimizer]) -> dict[str, ReduceLROnPlateau]:
    """ReduceLROnPlateau on the evaluation success rate (mode max) for actor and critic."""
    s = cfg.optim.scheduler
    return {
        k: ReduceLROnPlateau(opt, mode="max", factor=s.factor, patience=s.patience, min_lr=s.min_lr)
        for k, opt in optimizers.items()
        if k != "alpha"
    }


# --------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------
def excluded_keys(cfg: DictConfig) -> list[Any]:
    """Subtrees never stored (``buffer.exclude``): camera, map, privileged info, the shield's bookkeeping."""
    keys = [str(k) for k in cfg.buffer.exclude]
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


def load_expert_buffer(cfg: DictConfig) -> TensorDictReplayBuffer:
    """Load the expert demos written by ``ReplayBuffer.dumps`` (or a ``TensorDict.memmap`` folder)."""
    path = Path(str(cfg.algo.bc.expert_path))
    if not path.exists():
        raise ConfigError(f"algo.bc.expert_path={str(path)!r} does not exist")
    if (path / "storage").is_dir():
        with open(path / "storage" / "storage_metadata.json") as f:
            n = int(json.load(f)["len"])
        if n == 0:
            raise ConfigError(f"algo.bc.expert_path={str(path)!r} holds an empty buffer")
        from tensordict import TensorDict

        # the dumped storage keeps its full capacity on disk; only the first ``len`` rows hold data
        data = TensorDict.load_memmap(path / "storage")[:n]
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(n), batch_size=int(cfg.algo.bc.batch_size),
            generator=torch.Generator().manual_seed(int(cfg.seed) + 1),
        )
        rb.extend(data.clone())
    else:
        from tensordict import TensorDict

        data = TensorDict.load_memmap(path)
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(data.numel()), batch_size=int(cfg.algo.bc.batch_size),
            generator=torch.Generator().manual_seed(int(cfg.seed) + 1),
        )
        rb.extend(data.reshape(-1))
    sample = rb.sample(1)
    for key in ("observation", "action"):
        if key not in sample.keys():
            raise ConfigError(f"algo.bc.expert_path={str(path)!r}: the expert buffer has no {key!r} entry")
    return rb


def make_collector(
    cfg: DictConfig,
    policy: nn.Module,
    *,
    seed: int,
    total_frames: int,
    init_random_frames: int,
) -> Collector | MultiSyncCollector:
    """``Collector`` over one env, or ``MultiSyncCollector`` over ``collector.num_workers`` workers."""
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

    ``collector.address`` null starts a local Ray instance (sized to the workers); otherwise it joins that
    cluster, so the same recipe runs on a laptop and on a real cluster."""
    try:
        import ray  # noqa: F401
        from torchrl.collectors.distributed import RayCollector
    except ImportError as err:
        raise ConfigError(f"collector.type='ray' needs ray (pip install -e .[distributed]): {err}") from err
    n = int(cfg.collector.num_workers)
    repo = str(Path(__file__).resolve().parents[1])
    # MUJOCO_GL only when the caller set it: the default ray-cast camera needs no GL in the workers
    runtime_env = {"env_vars": {**{k: os.environ[k] for k in ("MUJOCO_GL",) if k in os.environ}, "PYTHONPATH": repo}}
    if cfg.collector.get("address"):
        init = {"address": str(cfg.collector.address), "runtime_env": runtime_env, "ignore_reinit_error": True}
    else:
        init = {"num_cpus": max(n, 1), "include_dashboard": False, "ignore_reinit_error": True,
                "runtime_env": runtime_env}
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


# --------------------------------------------------------------------------------------------
# update step, one per algo (the loop in train.py stays the same for all)
# --------------------------------------------------------------------------------------------
def make_update(
    cfg: DictConfig, loss: LossModule, optimizers: dict[str, torch.optim.Optimizer], target_updater: SoftUpdate
) -> Callable[[TensorDictBase, TensorDictBase | None, int], dict[str, float]]:
    """Returns ``update(batch, expert_batch, update_index) -> metrics``."""
    name = cfg.algo.name

    def _step(keys: tuple[str, ...], value: torch.Tensor) -> None:
        for k in keys:
            optimizers[k].zero_grad(set_to_none=True)
        value.backward()
        for k in keys:
            optimizers[k].step()

    def update(batch: TensorDictBase, expert: TensorDictBase | None, index: int) -> dict[str, float]:
        out: dict[str, float] = {}
        if name in ("td3", "ae_td3"):
            q_loss, _ = loss.value_loss(batch)
            _step(("critic",), q_loss)
            out["loss_qvalue"] = q_loss.item()
            if index % int(cfg.algo.actor_delay) == 0:  # TD3's delayed actor update
                if name == "ae_td3":
                    a_loss, meta = loss.actor_loss(batch, expert)
                    out.update(lambda_bc=meta["lambda_bc"].item(), bc_error=meta["bc_error"].item())
                else:
                    a_loss, _ = loss.actor_loss(batch)
                _step(("actor",), a_loss)
                target_updater.step()
                if name == "ae_td3":
                    loss.bc.step()
                out["loss_actor"] = a_loss.item()
        elif name == "ddpg":
            td = loss(batch)
            _step(("actor", "critic"), td["loss_actor"] + td["loss_value"])
            target_updater.step()
            out.update(loss_actor=td["loss_actor"].item(), loss_qvalue=td["loss_value"].item())
        elif name == "sac":
            td = loss(batch)
            _step(("actor", "critic", "alpha"), td["loss_actor"] + td["loss_qvalue"] + td["loss_alpha"])
            target_updater.step()
            out.update(loss_actor=td["loss_actor"].item(), loss_qvalue=td["loss_qvalue"].item(),
                       alpha=td["alpha"].item())
        else:  # dqn
            td = loss(batch)
            _step(("critic",), td["loss"])
            target_updater.step()
            out["loss_qvalue"] = td["loss"].item()
        return out

    return update


def hard_sync_target_actor(loss: LossModule) -> None:
    """After BC pre-training the target actor must start from the pre-trained actor too."""
    target = getattr(loss, "_modules", {}).get("target_actor_network_params")
    if target is not None:
        target.data.update_(loss.actor_network_params.data)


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
    for name, key in (("success", cfg.env.success_key), ("collision", cfg.env.collision_key)):
        flag = _flag(batch, list(key))
        if flag is not None:
            stats[name] = flag[done].float().tolist()
    return stats


@torch.no_grad()
def evaluate(cfg: DictConfig, env: EnvBase, policy: nn.Module) -> dict[str, float]:
    """Deterministic policy on ``eval.episodes`` held-out seeds (the same seeds every time)."""
    base = int(cfg.seed) + int(cfg.eval.seed_offset)
    returns, successes, collisions, lengths = [], [], [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for i in range(int(cfg.eval.episodes)):
            env.set_seed(base + i)
            td = env.rollout(int(cfg.env.max_steps), policy, break_when_any_done=True)
            returns.append(td.get(("next", "reward")).sum().item())
            lengths.append(float(td.shape[-1]))
            for out, key in ((successes, cfg.env.success_key), (collisions, cfg.env.collision_key)):
                flag = _flag(td, list(key))
                out.append(float(flag.any()) if flag is not None else float("nan"))
    mean = lambda xs: float(np.mean(xs)) if xs else float("nan")  # noqa: E731
    return {"return": mean(returns), "success": mean(successes), "collision": mean(collisions),
            "length": mean(lengths)}


# --------------------------------------------------------------------------------------------
# checkpoints: <run_dir>/checkpoints/frames_<N>/{state.pt, replay_buffer/}, pointer file "latest"
# --------------------------------------------------------------------------------------------
def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_checkpoint(ckpt_root: Path, state: dict[str, Any], replay_buffer: TensorDictReplayBuffer, keep: int = 2) -> Path:
    """Write into a temp folder, then ``os.replace`` it in and move the ``latest`` pointer.

    A SIGKILL at any point leaves either the previous checkpoint or the new one, never half of one.
    """
    ckpt_root.mkdir(parents=True, exist_ok=True)
    name = f"frames_{int(state['counters']['frames']):012d}"
    tmp = ckpt_root / f".tmp_{name}_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    torch.save(state, tmp / "state.pt")
    if len(replay_buffer):
        replay_buffer.dumps(tmp / "replay_buffer")
    final = ckpt_root / name
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    _write_text_atomic(ckpt_root / "latest", name)
    done = sorted(p for p in ckpt_root.glob("frames_*") if p.is_dir())
    for old in done[: max(0, len(done) - max(1, keep))]:
        if old.name != name:
            shutil.rmtree(old, ignore_errors=True)
    for stale in ckpt_root.glob(".tmp_*"):
        shutil.rmtree(stale, ignore_errors=True)
    return final


def latest_checkpoint(ckpt_root: Path) -> Path | None:
    pointer = ckpt_root / "latest"
    if not pointer.exists():
        return None
    path = ckpt_root / pointer.read_text().strip()
    return path if (path / "state.pt").exists() else None


def load_checkpoint(path: Path, replay_buffer: TensorDictReplayBuffer) -> dict[str, Any]:
    """Load ``state.pt`` and refill ``replay_buffer`` from the checkpoint's memmap copy."""
    state = torch.load(path / "state.pt", weights_only=False)
    if (path / "replay_buffer").exists():
        replay_buffer.loads(path / "replay_buffer")
    return state


def git_revision() -> str:
    """The commit that produced a run (recorded next to saved actors)."""
    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
            cwd=Path(__file__).resolve().parent,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


class Timer:
    """Wall-clock seconds since construction, for throughput logs."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.t0
