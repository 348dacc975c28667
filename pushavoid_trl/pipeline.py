"""``make_env``: the whole pipeline of DESIGN.md, the orchard env plus perception, map, render and shield."""
from __future__ import annotations

from typing import Any, Literal

from torchrl.envs import ActionMask, InitTracker, RewardSum, StepCounter, TransformedEnv

from pushavoid_trl.gaussians import GaussianMapConfig, RenderConfig
from pushavoid_trl.perception.segmenter import SegmenterNoise
from pushavoid_trl.transforms import make_perception_transforms

# The one list of subtrees that replay buffers never store (the training recipe's buffers, the expert
# collection's ``store_keys`` check and the docs read it): raw frames and the map (heavy), privileged sim
# ``info``, the shield's bookkeeping (``action_mask`` stays), the actor's pre-tanh ``param``, and the
# ``gaussian_obs`` / ``proprio`` parts that ``observation`` already holds.
REPLAY_EXCLUDED_KEYS = ("camera", "gaussians", "gaussian_obs", "info", "shield", "param", "proprio")
HEAVY_KEYS = REPLAY_EXCLUDED_KEYS  # the earlier name
# State that its transforms keep themselves and no step reads back from the tensordict (the map lives in
# ``GaussianMap.map``; the camera frame is consumed within its step). A collector's rollout may drop it: the
# 16,384-slot map alone is 2.8 MB a frame (``gaussians`` and ``next/gaussians``), so a 1,000-frame batch held
# about 3 GB of it before the replay buffer's exclusion ran.
ROLLOUT_EXCLUDED_KEYS = ("camera", "gaussians")


def make_env(
    scenario: str = "random",
    seed: int = 0,
    *,
    noise: SegmenterNoise | None = None,
    map_cfg: GaussianMapConfig = GaussianMapConfig(),
    render_cfg: RenderConfig = RenderConfig(),
    shield: bool = True,
    action: Literal["preference", "index"] = "preference",
    shield_options: dict | None = None,
    mask_gripper_noops: bool = True,
    gripper_mask: dict | None = None,
    max_steps: int = 600,
    num_envs: int | None = None,
    primitive_history: int = 1,
    cage_sensor: bool | str = False,
    **overrides: Any,
) -> TransformedEnv:
    """Raw orchard env (``make_orchard_env(scenario, seed, **overrides)``) + SemanticProbabilities,
    GaussianMap, GaussianRender, ProprioState, the 425-d ``observation``, the ActionShield,
    ``previous_primitive`` (:class:`~pushavoid_trl.transforms.previous_primitive.PreviousPrimitive`) and
    StepCounter / RewardSum / InitTracker.

    ``action="preference"`` (TD3, DDPG, SAC, AE-TD3): the outer action is the preference vector
    ``Bounded(-1, 1, (8,))`` and the shield's masked argmax picks the primitive. ``action="index"`` (DQN):
    the action stays a primitive index and, with the shield on, torchrl's ``ActionMask`` reads
    ``action_mask``. ``shield=False`` keeps the conversion (plain argmax) but masks nothing, for the
    unshielded baselines. With the shield on, ``mask_gripper_noops`` (default) also masks 'open' on an open
    gripper, 'close' on a closed one and either once the fingers stall
    (:class:`~pushavoid_trl.transforms.gripper_mask.GripperNoOpMask`: a deterministic actor that picks a no-op
    never leaves that state; ``gripper_mask`` takes its keywords, e.g. ``{"open_patience": 12}``). ``noise`` / ``map_cfg`` / ``render_cfg`` configure perception
    (``SegmenterNoise.off()`` for exact classes); every other keyword goes to the env and an unknown one
    raises there. The segmenter and the map are seeded from ``seed``.

    ``num_envs=N`` builds N envs in this process (:class:`~pushavoid_trl.envs.torchrl_env.BatchedOrchardEnv`),
    batch size ``(N,)``: env i is seeded ``seed + i`` (physics, segmenter and map alike, so it follows the
    trajectory of ``make_env(scenario, seed + i)``), and perception, map, render, proprio and shield run once
    over the batch. ``None`` (default) is one env of batch size ``()``.

    ``primitive_history=K`` (> 1) also writes ``primitive_history``, the last K ``previous_primitive`` one-hots
    (:func:`~pushavoid_trl.transforms.previous_primitive.make_primitive_history`), for an actor that reads them
    (``algo.primitive_history``). ``cage_sensor=True`` also writes ``cage_sensor``, the task's entrapment detector
    as a float (:func:`~pushavoid_trl.transforms.cage_sensor.make_cage_sensor`: an oracle in-hand sensor, not in
    the paper), for an actor that reads it (``algo.cage_sensor``); ``cage_sensor="geometry"`` writes the nearest
    tree points around the cage instead (the task's ``info/cage_geometry``, built with ``cage_geometry=True``).
    """
    from pushavoid_trl.envs.torchrl_env import make_batched_orchard_env, make_orchard_env  # heavy; import late
    from pushavoid_trl.transforms.cage_sensor import cage_sensor_kind, make_cage_sensor
    from pushavoid_trl.transforms.gripper_mask import GripperNoOpMask
    from pushavoid_trl.transforms.orchard_shield import make_orchard_shield
    from pushavoid_trl.transforms.previous_primitive import PreviousPrimitive, make_primitive_history

    if action not in ("preference", "index"):
        raise ValueError(f"action must be 'preference' or 'index', got {action!r}")
    if isinstance(primitive_history, bool) or not isinstance(primitive_history, int) or primitive_history < 1:
        raise ValueError(f"primitive_history must be a positive int (1: previous_primitive only), "
                         f"got {primitive_history!r}")
    sensor = cage_sensor_kind(cage_sensor)
    if sensor == "geometry":
        overrides["cage_geometry"] = True
    if num_envs is None:
        base = make_orchard_env(scenario=scenario, seed=seed, max_steps=max_steps, **overrides)
    else:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int (or None for one unbatched env), got {num_envs!r}")
        base = make_batched_orchard_env(num_envs, scenario=scenario, seed=seed, max_steps=max_steps, **overrides)
    env = TransformedEnv(base)
    for t in make_perception_transforms(base.geom_classes, map_cfg, render_cfg, noise=noise, seed=seed,
                                        num_envs=num_envs):
        env.append_transform(t)
    env.append_transform(make_orchard_shield(enabled=shield, action_mode=action, **(shield_options or {})))
    if shield and mask_gripper_noops:  # read by the shield's argmax (and ActionMask) at the next step
        env.append_transform(GripperNoOpMask(**(gripper_mask or {})))
    if action == "index" and shield:
        env.append_transform(ActionMask())
    env.append_transform(PreviousPrimitive())  # the step's executed primitive, one-hot (read by actors that want it)
    if primitive_history > 1:
        env.append_transform(make_primitive_history(primitive_history))
    if sensor is not None:
        env.append_transform(make_cage_sensor(sensor))
    env.append_transform(StepCounter(max_steps))
    env.append_transform(RewardSum())
    env.append_transform(InitTracker())
    return env


def make_env_from_config(cfg) -> TransformedEnv:
    """The recipes' env factory (``env.factory``): one mapping with ``scenario``, ``seed``, ``shield``,
    ``action_space`` (``continuous`` = preference vector, ``discrete`` = primitive index), ``max_steps``,
    ``kwargs`` (passed to :func:`make_env`) and optionally ``num_envs`` (a batched env, see :func:`make_env`) and
    ``camera_pitch_deg`` (the eye-in-hand camera's pitch, ``EyeInHandCamera``)."""
    space = str(cfg["action_space"])
    if space not in ("continuous", "discrete"):
        raise ValueError(f"env action_space must be 'continuous' or 'discrete', got {space!r}")
    kwargs = dict(cfg.get("kwargs") or {})
    if cfg.get("camera_pitch_deg", 0.0):  # the env node's own key (recipes/conf/env/orchard.yaml); checked there
        kwargs["camera_pitch_deg"] = cfg["camera_pitch_deg"]
    num_envs = cfg.get("num_envs", None)
    return make_env(str(cfg["scenario"]), int(cfg["seed"]), shield=bool(cfg["shield"]),
                    action="preference" if space == "continuous" else "index",
                    max_steps=int(cfg["max_steps"]), num_envs=None if num_envs is None else int(num_envs), **kwargs)


make_env_from_config.supports_num_envs = True  # recipes pass collector.envs_per_worker as ``num_envs``
