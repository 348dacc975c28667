"""The evaluator's method registry: how each method meets the env (``METHOD_ENV``, ``make_method_env``) and how
its policy is built (``load_policy``: a trained actor from ``<run_dir>/actor.pt``, RRT-Connect, the expert).

``pushavoid_trl.modules.load_policy`` and ``pushavoid_trl.modules.policy`` re-export it for old imports."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import OmegaConf
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from pushavoid_trl.algorithms import ALGORITHMS, LEARNED, get_algorithm
from pushavoid_trl.algorithms.td3 import cage_sensor as actor_cage_sensor
from pushavoid_trl.algorithms.td3 import primitive_history_length
from pushavoid_trl.checkpoint import load_actor_file
from pushavoid_trl.envs.orchard.entities import same_camera_pitch
from pushavoid_trl.envs.torchrl_env import orchard_base
from pushavoid_trl.transforms.cage_sensor import CAGE_SENSOR_KEY, cage_sensor_option
from pushavoid_trl.transforms.previous_primitive import PRIMITIVE_HISTORY_KEY

# How each method meets the env (paper section 3.3): the learned ones as the algorithm registry says (AE-TD3
# shielded; the TD3/DDPG/SAC/DQN baselines unshielded, the shield still turning a preference vector into its
# argmax); RRT-Connect unshielded and the expert shielded.
METHOD_ENV = {
    **{name: dict(shield=a.shielded, action=a.env_action) for name, a in ALGORITHMS.items()},
    "rrt_connect": dict(shield=False, action="preference"),
    "rrt_connect_push": dict(shield=False, action="preference"),
    "expert": dict(shield=True, action="preference"),
}

__all__ = ["LEARNED", "METHOD_ENV", "PRIVILEGED_METHODS", "RRT_METHODS", "build_actor", "checkpoint_env_options", "load_actor", "load_policy", "make_method_env"]


def make_method_env(method: str, scenario: str, seed: int, **options: Any) -> EnvBase:
    """The pipeline (``pushavoid_trl.make_env``) set up the way ``method`` meets it (``METHOD_ENV``)."""
    from pushavoid_trl.pipeline import make_env

    if method not in METHOD_ENV:
        raise ValueError(f"unknown method {method!r}; expected one of {sorted(METHOD_ENV)}")
    return make_env(scenario, seed, **{**METHOD_ENV[method], **options})


# The two RRT-Connect baselines and the defaults of each (``planner.<method>`` in recipes/conf/evaluate.yaml
# overrides them key by key). ``rrt_connect`` is the paper's; ``rrt_connect_push`` the earlier, labelled extra.
RRT_METHODS = ("rrt_connect", "rrt_connect_push")
RRT_DEFAULTS: dict[str, dict[str, Any]] = {
    "rrt_connect": dict(variant="whole"),
    # the earlier baseline's planner: bounding spheres at 3 sigma, no clearance, 4-D, one plan, 2 s cap
    "rrt_connect_push": dict(variant="push", obstacle_model="sphere", k_sigma=3.0, clearance_m=0.0,
                             resolution=0.005, replan_budget=1, plan_wall_limit_s=2.0),
}
# Methods that read privileged state by design: the scripted expert (a demonstrator for AE-TD3's buffer and a
# reference, never a baseline). tests/test_privileged_state.py proves every other method runs without it.
PRIVILEGED_METHODS = ("expert",)


def _rrt_connect_policy(env: EnvBase, seed: int, method: str = "rrt_connect",
                        planner: dict[str, Any] | None = None) -> TensorDictModuleBase:
    """RRT-Connect over the robot's own Gaussian map, to the fruit centre the map gives (``ProprioState``'s
    estimate), every Gaussian but the target fruit's an obstacle (see ``planners.rrt_connect.GraspRRTPolicy``).

    ``planner`` is the method's config block (``RRTConfig`` keys) over :data:`RRT_DEFAULTS`. The policy never
    holds the env's task: ``goal_source="simulator"`` (a diagnostic that reproduces the old privileged goal)
    is the only option that reads the scene, and it is refused unless asked for.
    """
    import numpy as np

    from pushavoid_trl.envs.orchard.task import BIN_POS
    from pushavoid_trl.kinematics import ArmKinematics
    from pushavoid_trl.conventions.classes import FRUIT
    from pushavoid_trl.planners.rrt_connect import GraspRRTPolicy, RRTConfig, RRTConnectPlanner

    if method not in RRT_METHODS:
        raise ValueError(f"unknown RRT method {method!r}; expected one of {RRT_METHODS}")
    cfg = RRTConfig.from_mapping({**RRT_DEFAULTS[method], **dict(planner or {})})
    kin = ArmKinematics()
    rrt = RRTConnectPlanner(lambda q: kin.capsules(q, 0.0), kin.lower.numpy(), kin.upper.numpy(),
                            k_sigma=cfg.k_sigma, resolution=cfg.resolution, time_limit_s=cfg.plan_wall_limit_s,
                            obstacle_model=cfg.obstacle_model, clearance=cfg.clearance_m,
                            max_checks=cfg.max_checks_per_plan, fixed_wrist=cfg.variant == "whole")

    def ik(tcp: np.ndarray, wrist: float) -> np.ndarray:
        """Closed-form TCP -> joints for the RPPR arm (the TCP sits on the wrist's roll axis)."""
        q = np.stack([kin.observation_configuration(p, standoff=0.0) for p in np.asarray(tcp).reshape(-1, 3)])
        q[:, 3] = wrist
        return q

    true_fruit = None
    if cfg.goal_source == "simulator":
        task = orchard_base(env).task
        true_fruit = lambda: np.asarray(task.scene.fruit, float)  # noqa: E731  (diagnostic only)
    return GraspRRTPolicy(rrt, lambda q: kin.ee_pose(q)[..., :3, 3], ik, BIN_POS + np.array([0.0, 0.0, 0.6]),
                          config=cfg, seed=seed, output=METHOD_ENV[method]["action"], fruit_class=FRUIT,
                          true_fruit=true_fruit)


def build_actor(algo: str, obs_dim: int, action_spec, model_cfg: dict[str, Any], *, action_mask: bool = False,
                previous_primitive: bool = False, primitive_history: int = 1, cage_sensor: bool | str = False):
    """The same network the registry's ``make_agent`` builds for ``algo`` (no exploration module)."""
    model = {"num_cells": list(model_cfg.get("num_cells", (512, 512))),
             "activation": str(model_cfg.get("activation", "relu"))}
    cfg = OmegaConf.create({"model": model, "algo": {"use_action_mask": bool(action_mask),
                                                     "previous_primitive": bool(previous_primitive),
                                                     "primitive_history": int(primitive_history),
                                                     "cage_sensor": cage_sensor}})
    return get_algorithm(algo).make_actor(cfg, obs_dim, action_spec)


def saved_primitive_history(saved: dict[str, Any]) -> int:
    """K of the saved actor's ``algo.primitive_history``, read as training read it
    (``algorithms.td3.primitive_history_length``: 1 for an actor that reads at most ``previous_primitive``, and for
    files saved before the option existed)."""
    return primitive_history_length(OmegaConf.create({"algo": dict(saved["config"]["algo"])}))


def checkpoint_env_options(checkpoint: str | Path | None) -> dict[str, Any]:
    """What ``make_env`` must add for the actor in ``checkpoint`` to find its inputs: ``primitive_history=K`` for
    an actor that reads the last K executed primitives, ``cage_sensor=True`` (or ``"geometry"``) for one that reads
    the oracle cage sensor, ``camera_pitch_deg`` for one trained on a pitched camera; nothing otherwise (or without a checkpoint)."""
    if checkpoint is None:
        return {}
    saved = load_actor_file(Path(checkpoint))
    k = saved_primitive_history(saved)
    pitch, sensor = saved_camera_pitch(saved), saved_cage_sensor(saved)
    return {**({"primitive_history": k} if k > 1 else {}),
            **({"cage_sensor": sensor} if sensor else {}),
            **({"camera_pitch_deg": pitch} if pitch else {})}


def env_camera_pitch(env: EnvBase) -> float | None:
    """The pitch of the orchard camera under ``env``'s transforms (``None`` for an env that is not the orchard)."""
    task = getattr(orchard_base(env), "task", None)
    camera = getattr(task, "camera", None)
    return getattr(camera, "pitch_deg", None)


def saved_camera_pitch(saved: dict[str, Any]) -> float:
    """The camera pitch the saved actor was trained with (``env.camera_pitch_deg``; absent in older files: 0)."""
    return float((saved["config"].get("env") or {}).get("camera_pitch_deg", 0.0))


def saved_cage_sensor(saved: dict[str, Any]) -> bool | str:
    """The saved actor's ``algo.cage_sensor`` as ``make_env`` takes it: ``False`` (absent in older files), ``True``
    (the flag) or ``"geometry"``."""
    return cage_sensor_option(actor_cage_sensor(OmegaConf.create({"algo": dict(saved["config"]["algo"])})))


def load_actor(checkpoint: str | Path, env: EnvBase) -> tuple[TensorDictModuleBase, dict[str, Any]]:
    """Rebuild the actor saved in ``checkpoint`` against ``env``'s specs and load its weights.

    The file is read with ``weights_only=True`` (``pushavoid_trl.checkpoint``): one that would need arbitrary
    unpickling is refused, naming it, before anything in it runs."""
    saved = load_actor_file(Path(checkpoint))
    algo, cfg = saved["algo"], saved["config"]
    obs_dim = env.observation_spec["observation"].shape[-1]
    mask = bool(cfg["algo"].get("use_action_mask", False))  # only DQN's actor reads it
    prev = bool(cfg["algo"].get("previous_primitive", False))  # absent in files saved before the option existed
    history = saved_primitive_history(saved)
    if history > 1 and PRIMITIVE_HISTORY_KEY not in env.observation_spec.keys():
        raise ValueError(f"checkpoint {checkpoint} holds an actor that reads {PRIMITIVE_HISTORY_KEY!r} (the last "
                         f"{history} primitives), which the env does not write: build it with "
                         f"make_env(..., primitive_history={history}) (checkpoint_env_options)")
    sensor = saved_cage_sensor(saved)
    if sensor and CAGE_SENSOR_KEY not in env.observation_spec.keys():
        raise ValueError(f"checkpoint {checkpoint} holds an actor that reads {CAGE_SENSOR_KEY!r}, which the env does "
                         f"not write: build it with make_env(..., cage_sensor={sensor!r}) (checkpoint_env_options)")
    pitch, env_pitch = saved_camera_pitch(saved), env_camera_pitch(env)
    if env_pitch is not None and not same_camera_pitch(pitch, env_pitch):
        raise ValueError(f"checkpoint {checkpoint} holds an actor trained with camera_pitch_deg={pitch:g}, but the "
                         f"env's camera has {env_pitch:g}: build it with make_env(..., camera_pitch_deg={pitch:g}) "
                         "(checkpoint_env_options)")
    # the unbatched spec: an actor for a batched env (make_env(num_envs=N)) holds (8,) bounds, as trained
    actor = build_actor(algo, obs_dim, env.action_spec_unbatched, cfg["model"], action_mask=mask,
                        previous_primitive=prev, primitive_history=history, cage_sensor=sensor)
    actor.load_state_dict(saved["actor"])
    actor.eval()
    return actor, saved


def load_policy(method: str, *, env: EnvBase, checkpoint: str | Path | None, seed: int = 0,
                planner: dict[str, Any] | None = None,
                low_grasp: dict[str, Any] | None = None, direct_place: bool = False,
                loop_break: dict[str, Any] | None = None) -> TensorDictModuleBase:
    """The evaluator's hook (``pushavoid_trl.evaluation.runner.orchard_episode``) for learned methods.

    The evaluator runs it under ``ExplorationType.DETERMINISTIC``: the TD3-family actors have no
    noise in them, SAC takes its TanhNormal's deterministic action, DQN is greedy. ``seed`` is unused:
    a deterministic actor has nothing to seed. ``planner`` is the RRT methods' config block (``RRTConfig`` keys).
    ``low_grasp``: a shielded learned method's actor under ``modules.low_grasp.LowGrasp`` with these keyword
    arguments (the evaluator's ``low_grasp`` option; not the paper's, docs/agents.md "Session 35").
    ``direct_place``: that actor (under LowGrasp, if also given) under ``modules.direct_place.DirectPlace``, which
    carries a held fruit straight to the bin (the evaluator's ``direct_place`` option; docs/agents.md "Session 39").
    ``loop_break``: the actor itself under ``modules.loop_break.LoopBreak`` with these keyword arguments (inside
    the other two), which runs an untried primitive where the actor comes back to a state again (the evaluator's
    ``loop_break`` option; docs/agents.md "Session 40").
    """
    if method in RRT_METHODS:
        return _rrt_connect_policy(env, seed, method, planner)
    if method == "expert":
        from pushavoid_trl.modules.expert import PushAndGraspExpert

        # the shielded env takes a preference vector: the expert's graded preferences go in ``action``, its own
        # primitive choice aside (``expert_index``), so the shield, not the expert, has the last word
        return PushAndGraspExpert(env, action_key="expert_index", pref_key="action")
    if method not in LEARNED:
        raise ValueError(f"unknown method {method!r}; expected one of {sorted(METHOD_ENV)}")
    if checkpoint is None:
        raise ValueError(f"{method}: a learned method needs a checkpoint")
    actor, saved = load_actor(checkpoint, env)
    if saved["algo"] != method:
        raise ValueError(f"checkpoint {checkpoint} holds a {saved['algo']!r} actor, not {method!r}")
    wrappers = {"loop_break": loop_break is not None, "low_grasp": low_grasp is not None, "direct_place": direct_place}
    if any(wrappers.values()) and not METHOD_ENV[method]["shield"]:
        option = next(k for k, on in wrappers.items() if on)
        raise ValueError(f"{option}: {method} runs unshielded; the scripted wrappers need the shield's action_mask")
    if loop_break is not None:
        from pushavoid_trl.modules.loop_break import LoopBreak

        actor = LoopBreak(actor, **loop_break)
    if low_grasp is not None:
        from pushavoid_trl.modules.low_grasp import LowGrasp

        actor = LowGrasp(actor, **low_grasp)
    if direct_place:
        from pushavoid_trl.modules.direct_place import DirectPlace

        actor = DirectPlace(actor)
    return actor
