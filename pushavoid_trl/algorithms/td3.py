"""TD3 (Fujimoto et al. 2018) with torchrl's ``TD3Loss``: twin critics, target smoothing, delayed actor."""
from __future__ import annotations

import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule, SoftUpdate, TD3Loss

from pushavoid_trl.algorithms.base import (Agent, Algorithm, ConfigError, UpdateFn, adam, check_positive, mlp_sizes,
                                           optimizer_step)
from pushavoid_trl.modules.exploration import PrimitiveSwitch
from pushavoid_trl.modules.models import make_exploration, make_qvalue, make_td3_actor
from pushavoid_trl.transforms.cage_sensor import CAGE_SENSOR_KEY, cage_sensor_kind
from pushavoid_trl.transforms.cage_sensor import cage_sensor_width as sensor_width
from pushavoid_trl.transforms.previous_primitive import PREVIOUS_PRIMITIVE_KEY, PRIMITIVE_HISTORY_KEY


def make_actor(cfg: DictConfig, obs_dim: int, action_spec: TensorSpec) -> nn.Module:
    """MLP -> tanh into the action bounds (also DDPG's and AE-TD3's actor); ``algo.previous_primitive`` adds the
    last executed primitive as an input, ``algo.primitive_history`` the last K of them, ``algo.cage_sensor`` the
    oracle cage sensor (docs/agents.md)."""
    cells, act = mlp_sizes(cfg)
    return make_td3_actor(obs_dim, action_spec, cells, act, previous_primitive_key=memory_key(cfg),
                          history_length=primitive_history_length(cfg),
                          cage_sensor_key=CAGE_SENSOR_KEY if reads_cage_sensor(cfg) else None,
                          cage_sensor_width=cage_sensor_width(cfg))


def cage_sensor(cfg: DictConfig) -> str | None:
    """The kind of cage sensor the actor reads (``algo.cage_sensor``: false -> None, true -> ``"flag"``,
    ``geometry``; absent, as in the algos that do not declare it: None); a bad value is a ``ConfigError``."""
    try:
        return cage_sensor_kind(cfg.algo.get("cage_sensor", False), "algo.cage_sensor")
    except ValueError as e:
        raise ConfigError(str(e)) from None


def reads_cage_sensor(cfg: DictConfig) -> bool:
    """Whether the actor reads ``cage_sensor`` (either kind)."""
    return cage_sensor(cfg) is not None


def cage_sensor_width(cfg: DictConfig) -> int:
    """How many inputs the actor's cage sensor adds (0 without one)."""
    return sensor_width(cage_sensor(cfg))


def reads_previous_primitive(cfg: DictConfig) -> bool:
    """Whether the actor reads ``previous_primitive`` beside ``observation`` (``algo.previous_primitive``;
    absent, as in the algos that do not declare it: no)."""
    return bool(cfg.algo.get("previous_primitive", False))


def primitive_history_length(cfg: DictConfig) -> int:
    """K of ``algo.primitive_history``: how many executed primitives the actor reads (1 without the key, or when
    it reads none); a bad K, or K > 1 without ``algo.previous_primitive``, is a ``ConfigError`` naming the key."""
    if "primitive_history" not in cfg.algo:
        return 1
    check_positive(cfg, "algo.primitive_history")
    k = int(cfg.algo.primitive_history)
    if k > 1 and not reads_previous_primitive(cfg):
        raise ConfigError(f"algo.primitive_history={k} needs algo.previous_primitive=true (the history is of the "
                          "executed primitives it reads)")
    return k if reads_previous_primitive(cfg) else 1


def memory_key(cfg: DictConfig) -> str | None:
    """The actor's second input: ``primitive_history`` for K > 1, ``previous_primitive`` for K = 1, or none."""
    if not reads_previous_primitive(cfg):
        return None
    return PRIMITIVE_HISTORY_KEY if primitive_history_length(cfg) > 1 else PREVIOUS_PRIMITIVE_KEY


def make_agent(cfg: DictConfig, env: EnvBase) -> Agent:
    """Deterministic actor + one Q-net (the loss twins it) + annealed ``algo.exploration`` noise."""
    obs_dim = env.observation_spec["observation"].shape[-1]
    spec = env.action_spec
    cells, act = mlp_sizes(cfg)
    actor = make_actor(cfg, obs_dim, spec)
    qvalue = make_qvalue(obs_dim, spec.shape[-1], cells, act)
    noise = make_exploration(
        cfg.algo.exploration.kind,
        spec,
        sigma_init=cfg.algo.exploration.sigma_init,
        sigma_end=cfg.algo.exploration.sigma_end,
        annealing_num_steps=cfg.algo.exploration.annealing_frames,
    )
    switch = PrimitiveSwitch(noise, float(cfg.algo.exploration.get("switch_eps", 0.0)), seed=int(cfg.seed) + 2)
    return Agent(actor, qvalue, TensorDictSequential(actor, switch), actor, switch)


def loss_kwargs(cfg: DictConfig, env: EnvBase) -> dict:
    """``TD3Loss`` keyword arguments from ``algo`` (shared with AE-TD3)."""
    return dict(
        action_spec=env.action_spec,
        num_qvalue_nets=2,
        policy_noise=cfg.algo.policy_noise,
        noise_clip=cfg.algo.noise_clip,
        loss_function=cfg.algo.loss_function,
    )


def with_target_updater(cfg: DictConfig, loss: LossModule) -> tuple[LossModule, SoftUpdate]:
    """Value estimator at ``optim.gamma`` and a ``SoftUpdate`` at ``optim.tau`` (every algorithm)."""
    loss.make_value_estimator(gamma=cfg.optim.gamma)
    return loss, SoftUpdate(loss, tau=cfg.optim.tau)


def make_loss(cfg: DictConfig, agent: Agent, env: EnvBase) -> tuple[LossModule, SoftUpdate]:
    return with_target_updater(cfg, TD3Loss(agent.actor, agent.qvalue, **loss_kwargs(cfg, env)))


def make_optimizers(cfg: DictConfig, loss: LossModule) -> dict[str, torch.optim.Optimizer]:
    return {"actor": adam(cfg, loss.actor_network_params), "critic": adam(cfg, loss.qvalue_network_params)}


def make_update(cfg: DictConfig, loss: LossModule, optimizers: dict, target_updater: SoftUpdate) -> UpdateFn:
    """Critic every update; actor, targets (and AE-TD3's BC step counter) every ``algo.actor_delay``."""
    delay = int(cfg.algo.actor_delay)
    with_bc = hasattr(loss, "bc")  # AETD3Loss: the same step plus the BC term on the expert batch

    def update(batch, expert, index: int) -> dict[str, float]:
        q_loss, _ = loss.value_loss(batch)
        optimizer_step(optimizers, ("critic",), q_loss)
        out = {"loss_qvalue": q_loss.item()}
        if index % delay == 0:  # TD3's delayed actor update
            if with_bc:
                a_loss, meta = loss.actor_loss(batch, expert)
                out.update(lambda_bc=meta["lambda_bc"].item(), bc_error=meta["bc_error"].item())
            else:
                a_loss, _ = loss.actor_loss(batch)
            optimizer_step(optimizers, ("actor",), a_loss)
            target_updater.step()
            if with_bc:
                loss.bc.step()
            out["loss_actor"] = a_loss.item()
        return out

    return update


ALGORITHM = Algorithm(
    name="td3", shielded=False, action_space="continuous", uses_expert=False, make_actor=make_actor,
    make_agent=make_agent, make_loss=make_loss, make_optimizers=make_optimizers, make_update=make_update,
)
