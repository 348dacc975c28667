"""What every algorithm module provides, and the small pieces they share.

An :class:`Algorithm` is a record of factories, the way torchrl's sota-implementations split a method into
``make_*`` functions; the training recipe calls them in order and never branches on the algorithm's name.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Literal

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule, SoftUpdate

__all__ = ["Agent", "Algorithm", "ConfigError", "UpdateFn", "check_positive", "optimizer_step", "params"]

# update(batch, expert_batch_or_None, update_index) -> scalar metrics for the logs
UpdateFn = Callable[[TensorDictBase, "TensorDictBase | None", int], dict[str, float]]


class ConfigError(ValueError):
    """A bad config value; the message names the key (the recipes raise it too)."""


def check_positive(cfg: DictConfig, key: str, *, allow_zero: bool = False, integer: bool = True) -> None:
    """``key`` (dotted) holds a positive integer (or number, or >= 0); else a ``ConfigError`` naming it."""
    value = OmegaConf.select(cfg, key)
    ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type or not value >= 0 or (value == 0 and not allow_zero):  # NaN fails too
        kind = "integer" if integer else "number"
        bound = ">= 0" if allow_zero else "> 0"
        raise ConfigError(f"{key} must be a {kind} {bound}, got {value!r}")


@dataclass
class Agent:
    """What the loop needs: the network(s), the collection policy, the evaluation policy."""

    actor: nn.Module
    qvalue: nn.Module | None
    exploration_policy: nn.Module
    eval_policy: nn.Module
    exploration: nn.Module | None  # the annealed noise / epsilon module (has .step(frames))


@dataclass(frozen=True)
class Algorithm:
    """One registered method.

    ``shielded`` and ``action_space`` say how the paper runs it (section 3.3): AE-TD3 meets the env through
    the action shield, the baselines without it; ``continuous`` acts with the 8-d preference vector,
    ``discrete`` with a primitive index. The recipes' ``algo.shield`` / ``algo.action_space`` default to these
    (see ``recipes/conf/algo/*.yaml``), and the evaluator builds each method's env from them.
    """

    name: str
    shielded: bool
    action_space: Literal["continuous", "discrete"]
    uses_expert: bool  # needs ``algo.bc.expert_path`` (BC pre-training and the BC term)
    make_actor: Callable[[DictConfig, int, TensorSpec], nn.Module]  # the evaluation actor, no exploration
    make_agent: Callable[[DictConfig, EnvBase], Agent]
    make_loss: Callable[[DictConfig, Agent, EnvBase], tuple[LossModule, SoftUpdate]]
    make_optimizers: Callable[[DictConfig, LossModule], dict[str, torch.optim.Optimizer]]
    make_update: Callable[[DictConfig, LossModule, dict[str, torch.optim.Optimizer], SoftUpdate], UpdateFn]
    online: bool = True  # False: BC pre-training on the demos only, no env interaction (the ladder's BC rung)

    @property
    def env_action(self) -> Literal["preference", "index"]:
        """The ``action=`` argument of ``pushavoid_trl.make_env`` for this method."""
        return "index" if self.action_space == "discrete" else "preference"


def params(td: Any) -> list[nn.Parameter]:
    """The trainable leaves of a loss module's ``*_network_params`` TensorDict."""
    return [p for p in td.values(True, True) if isinstance(p, nn.Parameter)]


def optimizer_step(optimizers: dict[str, torch.optim.Optimizer], keys: Iterable[str], value: torch.Tensor) -> None:
    """zero_grad -> backward -> step on the named optimisers."""
    keys = tuple(keys)
    for k in keys:
        optimizers[k].zero_grad(set_to_none=True)
    value.backward()
    for k in keys:
        optimizers[k].step()


def adam(cfg: DictConfig, parameters: Any) -> torch.optim.Adam:
    """Adam at ``optim.lr`` / ``optim.weight_decay`` (one per parameter group, as torchrl's recipes do)."""
    return torch.optim.Adam(params(parameters), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)


def mlp_sizes(cfg: DictConfig) -> tuple[list[int], str]:
    """``model.num_cells`` and ``model.activation`` (paper: (512, 512) ReLU)."""
    return list(cfg.model.num_cells), str(cfg.model.activation)
