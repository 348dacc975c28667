"""Reseed a whole pipeline per trial: the scene and every random generator in its transforms.

``EnvBase.set_seed`` on a ``TransformedEnv`` seeds the base env only (TorchRL transforms have no seeding hook),
so the segmenter's detector noise and the map's voxel subsampling would carry on from the previous episode and
paired trials would see different noise per method. :func:`seed_pipeline` seeds them too, with the same
convention as :func:`pushavoid_trl.transforms.make_perception_transforms` (the k-th seeded component in chain
order gets ``seed + k``: segmenter ``seed``, map ``seed + 1``), so a reseeded env and a freshly built
``make_env(..., seed=seed)`` draw the same noise. :func:`seed_slot` does the same for one env of a batched
pipeline (evaluation's and the demo collection's queues).
"""
from __future__ import annotations

from collections.abc import Iterator

from torchrl.envs import EnvBase, Transform, TransformedEnv
from torchrl.envs.transforms import Compose

from pushavoid_trl.envs.torchrl_env import orchard_base


def _transforms(t: Transform | None) -> Iterator[Transform]:
    if t is None:
        return
    if isinstance(t, Compose):
        for c in t.transforms:
            yield from _transforms(c)
    else:
        yield t


def seeded_components(env: EnvBase) -> list:
    """The objects of ``env``'s transform chain (outermost env last) that own a generator, in chain order:
    any transform with ``set_seed``, or its ``segmenter`` with one."""
    chain: list[Transform] = []
    e = env
    while isinstance(e, TransformedEnv):
        chain = list(_transforms(e.transform)) + chain
        e = e.base_env
    out = []
    for t in chain:
        if callable(getattr(t, "set_seed", None)):
            out.append(t)
        elif callable(getattr(getattr(t, "segmenter", None), "set_seed", None)):
            out.append(t.segmenter)
    return out


def seed_pipeline(env: EnvBase, seed: int, scene: bool = True) -> None:
    """Seed the scene (``env.set_seed``, unless ``scene=False``: an env built with this seed already has it)
    and every generator of the pipeline's transforms for one trial."""
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {seed!r}")
    if scene:
        env.set_seed(seed)
    for k, c in enumerate(seeded_components(env)):
        c.set_seed(seed + k)


def seed_slot(env, i: int, seed: int) -> None:
    """Seed env ``i`` of a batched pipeline (``make_env(num_envs=N)``) for one trial, as a fresh
    ``make_method_env(..., seed)`` + ``seed_pipeline(env, seed, scene=False)`` is seeded: the scene's random
    state ``seed``, and env i's generator of the k-th seeded transform component ``seed + k``.

    The scene goes through ``BatchedOrchardEnv.seed_scene``, not ``set_seed``: that one resets the env right
    away, so the partial reset that follows would draw a second scene, not the trial's."""
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {seed!r}")
    orchard_base(env).seed_scene(i, seed)
    for k, c in enumerate(seeded_components(env)):
        gens = getattr(c, "generators", None)
        if gens is None:
            raise TypeError(f"{type(c).__name__} has no per-env generators: the env is not a batched pipeline")
        gens[i].manual_seed(seed + k)
