"""An exact copy of a one-env perception pipeline at its current step, for the expert's rehearsals.

The shield masks on the perceived map, which the camera, the detector's noise and the map's fusion build step by
step. A forecast on the truth (:class:`~pushavoid_trl.modules.shield_forecast.ShieldForecast`) cannot know what that
map will lack: session 30 traced `hybrid` seed 1's rigid contacts to a part of a branch the camera had seen and the
map had not fused. But nothing in the pipeline is unknowable. The physics is determined by the scene and the
executed primitives (``HarvestTask.executed_actions``), and every random draw of the transforms comes from a
generator of theirs. So a camera-enabled copy of the orchard env, replayed to the current step (:func:`replay_episode`),
under a snapshot of the pipeline's transforms (:func:`snapshot_transform`: their generators, the map and every other
tensor they hold, copied), steps as the pipeline itself would: ``tests/test_pipeline_copy.py`` checks the
observations, the shield's choices and the task's flags over a rehearsal.

It costs the full pipeline per step (~35 ms on one env, 2-core AMD EPYC), so the expert runs it only to check the
plan it is about to keep (``ExpertConfig.pipeline_check``), not for every plan it rehearses.
"""
from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np
import torch
from dm_control import composer
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, Transform, TransformedEnv
from torchrl.envs.transforms import Compose

from pushavoid_trl.envs.torchrl_env import OrchardEnv, orchard_base

REPLAY_TOLERANCE = 1e-9  # the largest qpos/qvel difference a replayed copy may show (replay_episode)


def replay_episode(copy_env: composer.Environment, real_env: composer.Environment):
    """Bring ``copy_env`` (a composer env built with ``real_env``'s task settings) to ``real_env``'s current state and
    return its time step there: replay the episode's scene, then the primitives executed so far (after any shield),
    one step each. A copy that does not then match (a physics that is not deterministic, a batched env's IK rounding
    differently) is an error that names the step count and the largest difference, never a silently wrong copy."""
    real_task = real_env.task
    history = list(real_task.executed_actions)
    copy_env.task.replay_scene(real_task.scene)
    ts = copy_env.reset()
    for a in history:
        ts = copy_env.step(np.array(a, dtype=np.int64))
    real, dup = real_env.physics.data, copy_env.physics.data
    gap = max(float(np.abs(dup.qpos - real.qpos).max()), float(np.abs(dup.qvel - real.qvel).max()))
    if gap > REPLAY_TOLERANCE or copy_env.task.phase != real_task.phase:
        raise RuntimeError(f"lookahead: the rehearsal copy replayed {len(history)} executed primitives but does "
                           f"not match the env (largest qpos/qvel difference {gap:.3g}, tolerance "
                           f"{REPLAY_TOLERANCE}; phase {copy_env.task.phase} against {real_task.phase})")
    return ts


def _is_state(value) -> bool:
    """What a transform carries from step to step and a copy must not share: tensors, tensordicts, generators (alone
    or in a per-env list) and seeded components (the segmenter)."""
    if isinstance(value, (torch.Tensor, TensorDictBase, torch.Generator)):
        return True
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, torch.Generator) for v in value):
        return True
    return callable(getattr(value, "set_seed", None))


def snapshot_transform(t: Transform) -> Transform:
    """A copy of ``t`` (a transform or a ``Compose`` of them, nested) that shares none of its state.

    Why not ``Transform.clone``: torchrl's clone is shallow, so the clone would draw from the very generators of the
    original and hold its map; and ``Compose.clone`` returns a plain ``Compose``, so a subclass (``ActionShield``,
    which adds only properties over its parts) is restored here."""
    if isinstance(t, Compose):
        c = Compose(*[snapshot_transform(x) for x in t.transforms])
        c.__class__ = type(t)  # ActionShield & co. keep no state of their own beyond their parts
        return c
    c = t.clone()
    for name, value in vars(t).items():
        if name in ("_parent", "_container") or not _is_state(value):  # the copy gets its own parent
            continue
        setattr(c, name, value.clone() if isinstance(value, TensorDictBase) else copy.deepcopy(value))
    return c


class PipelineCopy:
    """A copy of ``env`` (one unbatched perception pipeline: a ``TransformedEnv`` over an :class:`OrchardEnv`) that
    :meth:`start` brings to ``env``'s current step, to be stepped exactly as ``env`` would be.

    Args:
        env: the pipeline.
        make_base: builds the copy's orchard env (camera on), with ``env``'s task settings; called once.
    """

    def __init__(self, env: TransformedEnv, make_base: Callable[[], OrchardEnv]):
        if not supports_copy(env):
            raise ValueError(f"PipelineCopy copies one unbatched TransformedEnv over an OrchardEnv, got "
                             f"{type(env).__name__} of batch size {tuple(env.batch_size)}")
        self.env = env
        self._make_base = make_base
        self._base: OrchardEnv | None = None

    def start(self, td: TensorDictBase) -> tuple[TransformedEnv, TensorDictBase]:
        """``(copy, td)``: the copy at ``env``'s current step, and a clone of ``td``, the pipeline's tensordict
        there (the one its policy is about to act on)."""
        if self._base is None:
            self._base = self._make_base()
        replay_episode(self._base._env, orchard_base(self.env)._env)
        return TransformedEnv(self._base, snapshot_transform(self.env.transform)), td.clone()


def supports_copy(env: EnvBase) -> bool:
    """Whether :class:`PipelineCopy` can copy ``env``: one layer of transforms over one unbatched orchard env."""
    return isinstance(env, TransformedEnv) and tuple(env.batch_size) == () and isinstance(env.base_env, OrchardEnv)
