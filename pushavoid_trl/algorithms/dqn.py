"""DQN with torchrl's ``DQNLoss`` over the 8 primitives; epsilon-greedy, optionally masked by ``action_mask``."""
from __future__ import annotations

import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase
from torchrl.objectives import DQNLoss, LossModule, SoftUpdate

from pushavoid_trl.algorithms import td3
from pushavoid_trl.algorithms.base import Agent, Algorithm, UpdateFn, adam, mlp_sizes, optimizer_step
from pushavoid_trl.modules.models import make_dqn_actor, make_egreedy


def _mask_key(cfg: DictConfig) -> str | None:
    return "action_mask" if cfg.algo.get("use_action_mask", False) else None


def make_actor(cfg: DictConfig, obs_dim: int, action_spec: TensorSpec) -> nn.Module:
    """Greedy ``QValueActor``; with ``algo.use_action_mask`` it never picks a masked primitive."""
    cells, act = mlp_sizes(cfg)
    return make_dqn_actor(obs_dim, action_spec, cells, act, action_mask_key=_mask_key(cfg))


def make_agent(cfg: DictConfig, env: EnvBase) -> Agent:
    actor = make_actor(cfg, env.observation_spec["observation"].shape[-1], env.action_spec)
    egreedy = make_egreedy(
        env.action_spec,
        eps_init=cfg.algo.exploration.eps_init,
        eps_end=cfg.algo.exploration.eps_end,
        annealing_num_steps=cfg.algo.exploration.annealing_frames,
        action_mask_key=_mask_key(cfg),
    )
    return Agent(actor, None, TensorDictSequential(actor, egreedy), actor, egreedy)


def make_loss(cfg: DictConfig, agent: Agent, env: EnvBase) -> tuple[LossModule, SoftUpdate]:
    loss = DQNLoss(agent.actor, loss_function=cfg.algo.loss_function, delay_value=True,
                   double_dqn=cfg.algo.double_dqn, action_space=env.action_spec)
    return td3.with_target_updater(cfg, loss)


def make_optimizers(cfg: DictConfig, loss: LossModule) -> dict[str, torch.optim.Optimizer]:
    return {"critic": adam(cfg, loss.value_network_params)}


def make_update(cfg: DictConfig, loss: LossModule, optimizers: dict, target_updater: SoftUpdate) -> UpdateFn:
    def update(batch, expert, index: int) -> dict[str, float]:
        td = loss(batch)
        optimizer_step(optimizers, ("critic",), td["loss"])
        target_updater.step()
        return {"loss_qvalue": td["loss"].item()}

    return update


ALGORITHM = Algorithm(
    name="dqn", shielded=False, action_space="discrete", uses_expert=False, make_actor=make_actor,
    make_agent=make_agent, make_loss=make_loss, make_optimizers=make_optimizers, make_update=make_update,
)
