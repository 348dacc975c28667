"""Load a trained actor (``recipes/train.py`` writes ``<run_dir>/actor.pt``) as an evaluation policy."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from pushavoid_trl.algorithms import ALGORITHMS, LEARNED, get_algorithm
from pushavoid_trl.checkpoint import load_actor_file

# How each method meets the env (paper section 3.3): the learned ones as the algorithm registry says (AE-TD3
# shielded; the TD3/DDPG/SAC/DQN baselines unshielded, the shield still turning a preference vector into its
# argmax); RRT-Connect unshielded and the expert shielded.
METHOD_ENV = {
    **{name: dict(shield=a.shielded, action=a.env_action) for name, a in ALGORITHMS.items()},
    "rrt_connect": dict(shield=False, action="preference"),
    "expert": dict(shield=True, action="preference"),
}

__all__ = ["LEARNED", "METHOD_ENV", "build_actor", "load_actor", "load_policy", "make_method_env"]


def make_method_env(method: str, scenario: str, seed: int, **options: Any) -> EnvBase:
    """The pipeline (``pushavoid_trl.make_env``) set up the way ``method`` meets it (``METHOD_ENV``)."""
    from pushavoid_trl.pipeline import make_env

    if method not in METHOD_ENV:
        raise ValueError(f"unknown method {method!r}; expected one of {sorted(METHOD_ENV)}")
    return make_env(scenario, seed, **{**METHOD_ENV[method], **options})


def _rrt_connect_policy(env: EnvBase, seed: int) -> TensorDictModuleBase:
    """RRT-Connect to the pre-grasp configuration over the robot's own Gaussian map, every Gaussian an obstacle.

    The goal (the fruit, hence the pre-grasp pose) is the simulator's fruit position: generous to the baseline,
    whose failures then come from planning around the map, not from localisation. The fruit's own Gaussians
    are the target, not obstacles (no planner could reach a goal it must avoid); every other Gaussian,
    flexible or rigid, is an obstacle. The goal is the collision-free pre-grasp pose nearest the fruit among
    standoffs of 0.12-0.38 m on the approach ray and lateral/vertical offsets of up to 8 cm from it; from there
    the policy approaches the fruit in a straight line (see ``RRTConnectPolicy``)."""
    import numpy as np

    from pushavoid_trl.envs.orchard.task import BIN_POS
    from pushavoid_trl.kinematics import ArmKinematics
    from pushavoid_trl.perception.classes import FRUIT
    from pushavoid_trl.planners.rrt_connect import RRTConnectPlanner, RRTConnectPolicy

    task = env.base_env.task if hasattr(env, "base_env") else env.task
    kin = ArmKinematics()

    class _FreshEpisode(TensorDictModuleBase):
        """A new plan per episode: the scene (and its fruit) is only known once the env has reset."""

        in_keys = [("arm", "ee_pos")]
        out_keys = ["action"]

        def __init__(self):
            super().__init__()
            self._scene, self._inner = None, None

        def forward(self, td):
            if task.scene is not self._scene:
                self._scene = task.scene
                fruit = np.asarray(task.scene.fruit, float)
                planner = RRTConnectPlanner(lambda q: kin.capsules(q, 0.0), kin.lower.numpy(), kin.upper.numpy())
                g = td.get("gaussians")
                obstacles = g.copy().set("valid", g.get("valid") & (g.get("sem").argmax(-1) != FRUIT))
                goal = self._free_pregrasp(planner, obstacles, fruit)
                self._inner = RRTConnectPolicy(lambda q: kin.ee_pose(q)[..., :3, 3], fruit, BIN_POS + [0, 0, 0.6],
                                               planner=planner, goal_config=goal, seed=seed, output="preference")
                plan_td = td.copy()  # shallow: only the map's valid mask differs, for the planner
                plan_td.set("gaussians", obstacles)
                out = self._inner(plan_td)
                td.update(out.select(*self._inner.out_keys, strict=False))
                return td
            return self._inner(td)

        @staticmethod
        def _free_pregrasp(planner, obstacles, fruit: np.ndarray) -> np.ndarray:
            mean, bound = planner.obstacles(obstacles)
            horiz = np.append(fruit[:2] / np.linalg.norm(fruit[:2]), 0.0)
            side = np.array([-horiz[1], horiz[0], 0.0])
            cands, dists = [], []
            for standoff in np.arange(0.12, 0.381, 0.02):
                for dy in (0.0, -0.04, 0.04, -0.08, 0.08):
                    for dz in (0.0, -0.04, 0.04, -0.08, 0.08):
                        p = fruit - horiz * standoff + side * dy + np.array([0.0, 0.0, dz])
                        cands.append(kin.observation_configuration(p + horiz * standoff, standoff=standoff))
                        dists.append(np.linalg.norm(p - fruit))
            q = torch.tensor(np.stack(cands), dtype=torch.float32)
            free = ~planner.collides(q, mean, bound)
            if not bool(free.any()):
                return cands[0]  # nothing is free: RRT-Connect will report the failure itself
            order = np.argsort(np.where(free.numpy(), np.asarray(dists), np.inf))
            return cands[int(order[0])]

    return _FreshEpisode()



def build_actor(algo: str, obs_dim: int, action_spec, model_cfg: dict[str, Any], *, action_mask: bool = False):
    """The same network the registry's ``make_agent`` builds for ``algo`` (no exploration module)."""
    model = {"num_cells": list(model_cfg.get("num_cells", (512, 512))),
             "activation": str(model_cfg.get("activation", "relu"))}
    cfg = OmegaConf.create({"model": model, "algo": {"use_action_mask": bool(action_mask)}})
    return get_algorithm(algo).make_actor(cfg, obs_dim, action_spec)


def load_actor(checkpoint: str | Path, env: EnvBase) -> tuple[TensorDictModuleBase, dict[str, Any]]:
    """Rebuild the actor saved in ``checkpoint`` against ``env``'s specs and load its weights.

    The file is read with ``weights_only=True`` (``pushavoid_trl.checkpoint``): one that would need arbitrary
    unpickling is refused, naming it, before anything in it runs."""
    saved = load_actor_file(Path(checkpoint))
    algo, cfg = saved["algo"], saved["config"]
    obs_dim = env.observation_spec["observation"].shape[-1]
    mask = bool(cfg["algo"].get("use_action_mask", False))  # only DQN's actor reads it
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
    if method == "rrt_connect":
        return _rrt_connect_policy(env, seed)
    if method == "expert":
        from pushavoid_trl.modules.expert import PushAndGraspExpert

        return PushAndGraspExpert(env)
    if method not in LEARNED:
        raise ValueError(f"unknown method {method!r}; expected one of {sorted(METHOD_ENV)}")
    if checkpoint is None:
        raise ValueError(f"{method}: a learned method needs a checkpoint")
    actor, saved = load_actor(checkpoint, env)
    if saved["algo"] != method:
        raise ValueError(f"checkpoint {checkpoint} holds a {saved['algo']!r} actor, not {method!r}")
    return actor
