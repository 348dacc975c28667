"""SAC with torchrl's ``SACLoss``: TanhNormal actor, twin critics, learned temperature (its own Adam)."""
from __future__ import annotations

import torch
from omegaconf import DictConfig
from torch import nn
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule, SACLoss, SoftUpdate

from pushavoid_trl.algorithms import td3
from pushavoid_trl.algorithms.base import Agent, Algorithm, UpdateFn, adam, mlp_sizes, optimizer_step
from pushavoid_trl.modules.models import make_qvalue, make_sac_actor


def make_actor(cfg: DictConfig, obs_dim: int, action_spec: TensorSpec) -> nn.Module:
    cells, act = mlp_sizes(cfg)
    return make_sac_actor(obs_dim, action_spec, cells, act)


def make_agent(cfg: DictConfig, env: EnvBase) -> Agent:
    """The stochastic actor explores by itself: no extra exploration module."""
    obs_dim = env.observation_spec["observation"].shape[-1]
    cells, act = mlp_sizes(cfg)
    actor = make_actor(cfg, obs_dim, env.action_spec)
    qvalue = make_qvalue(obs_dim, env.action_spec.shape[-1], cells, act)
    return Agent(actor, qvalue, actor, actor, None)


def make_loss(cfg: DictConfig, agent: Agent, env: EnvBase) -> tuple[LossModule, SoftUpdate]:
    loss = SACLoss(agent.actor, agent.qvalue, num_qvalue_nets=2, loss_function=cfg.algo.loss_function,
                   alpha_init=cfg.algo.alpha_init, action_spec=env.action_spec)
    return td3.with_target_updater(cfg, loss)


def make_optimizers(cfg: DictConfig, loss: LossModule) -> dict[str, torch.optim.Optimizer]:
    return {
        "actor": adam(cfg, loss.actor_network_params),
        "critic": adam(cfg, loss.qvalue_network_params),
        "alpha": torch.optim.Adam([loss.log_alpha], lr=cfg.algo.alpha_lr),
    }


def make_update(cfg: DictConfig, loss: LossModule, optimizers: dict, target_updater: SoftUpdate) -> UpdateFn:
    def update(batch, expert, index: int) -> dict[str, float]:
        td = loss(batch)
        optimizer_step(optimizers, ("actor", "critic", "alpha"), td["loss_actor"] + td["loss_qvalue"] + td["loss_alpha"])
        target_updater.step()
        return {"loss_actor": td["loss_actor"].item(), "loss_qvalue": td["loss_qvalue"].item(),
                "alpha": td["alpha"].item()}

    return update


ALGORITHM = Algorithm(
    name="sac", shielded=False, action_space="continuous", uses_expert=False, make_actor=make_actor,
    make_agent=make_agent, make_loss=make_loss, make_optimizers=make_optimizers, make_update=make_update,
)
