"""Load a trained actor (``recipes/train.py`` writes ``<run_dir>/actor.pt``) as an evaluation policy."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from pushavoid_trl.modules.models import make_dqn_actor, make_sac_actor, make_td3_actor

LEARNED = ("ae_td3", "td3", "ddpg", "sac", "dqn")

__all__ = ["LEARNED", "build_actor", "load_actor", "load_policy"]


def build_actor(algo: str, obs_dim: int, action_spec, model_cfg: dict[str, Any], *, action_mask: bool = False):
    """The same network ``recipes.utils.make_agent`` builds for ``algo`` (no exploration module)."""
    cells = list(model_cfg.get("num_cells", (512, 512)))
    act = str(model_cfg.get("activation", "relu"))
    if algo == "dqn":
        return make_dqn_actor(obs_dim, action_spec, cells, act, action_mask_key="action_mask" if action_mask else None)
    if algo == "sac":
        return make_sac_actor(obs_dim, action_spec, cells, act)
    if algo in ("ae_td3", "td3", "ddpg"):
        return make_td3_actor(obs_dim, action_spec, cells, act)
    raise ValueError(f"unknown learned method {algo!r}; expected one of {LEARNED}")


def load_actor(checkpoint: str | Path, env: EnvBase) -> tuple[TensorDictModuleBase, dict[str, Any]]:
    """Rebuild the actor saved in ``checkpoint`` against ``env``'s specs and load its weights."""
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    saved = torch.load(path, map_location="cpu", weights_only=False)
    algo, cfg = saved["algo"], saved["config"]
    obs_dim = env.observation_spec["observation"].shape[-1]
    mask = algo == "dqn" and bool(cfg["algo"].get("use_action_mask", False))
    actor = build_actor(algo, obs_dim, env.action_spec, cfg["model"], action_mask=mask)
    actor.load_state_dict(saved["actor"])
    actor.eval()
    return actor, saved


def load_policy(method: str, *, env: EnvBase, checkpoint: str | Path | None, seed: int = 0) -> TensorDictModuleBase:
    """The evaluator's hook (``pushavoid_trl.evaluation.runner.orchard_episode``) for learned methods.

    The evaluator runs it under ``ExplorationType.DETERMINISTIC``: the TD3-family actors have no
    noise in them, SAC takes its TanhNormal's deterministic action, DQN is greedy. ``seed`` is unused:
    a deterministic actor has nothing to seed.
    """
    del seed
    if method not in LEARNED:
        raise ValueError(f"load_policy loads learned methods {LEARNED}; {method!r} is built elsewhere")
    if checkpoint is None:
        raise ValueError(f"{method}: a learned method needs a checkpoint")
    actor, saved = load_actor(checkpoint, env)
    if saved["algo"] != method:
        raise ValueError(f"checkpoint {checkpoint} holds a {saved['algo']!r} actor, not {method!r}")
    return actor
