"""DDPG with torchrl's ``DDPGLoss`` (delayed target actor), OU exploration from ``algo.exploration``."""
from __future__ import annotations

import torch
from omegaconf import DictConfig
from torchrl.envs import EnvBase
from torchrl.objectives import DDPGLoss, LossModule, SoftUpdate

from pushavoid_trl.algorithms import td3
from pushavoid_trl.algorithms.base import Agent, Algorithm, UpdateFn, adam, optimizer_step


def make_loss(cfg: DictConfig, agent: Agent, env: EnvBase) -> tuple[LossModule, SoftUpdate]:
    loss = DDPGLoss(agent.actor, agent.qvalue, loss_function=cfg.algo.loss_function, delay_actor=True)
    return td3.with_target_updater(cfg, loss)


def make_optimizers(cfg: DictConfig, loss: LossModule) -> dict[str, torch.optim.Optimizer]:
    return {"actor": adam(cfg, loss.actor_network_params), "critic": adam(cfg, loss.value_network_params)}


def make_update(cfg: DictConfig, loss: LossModule, optimizers: dict, target_updater: SoftUpdate) -> UpdateFn:
    def update(batch, expert, index: int) -> dict[str, float]:
        td = loss(batch)
        optimizer_step(optimizers, ("actor", "critic"), td["loss_actor"] + td["loss_value"])
        target_updater.step()
        return {"loss_actor": td["loss_actor"].item(), "loss_qvalue": td["loss_value"].item()}

    return update


ALGORITHM = Algorithm(
    name="ddpg", shielded=False, action_space="continuous", uses_expert=False, make_actor=td3.make_actor,
    make_agent=td3.make_agent, make_loss=make_loss, make_optimizers=make_optimizers, make_update=make_update,
)
