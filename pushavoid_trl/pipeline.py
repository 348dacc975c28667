"""``make_env``: the orchard env with the perception chain, observation (425,)."""
from __future__ import annotations

from typing import Any

from torchrl.envs import TransformedEnv

from pushavoid_trl.gaussians import GaussianMapConfig, RenderConfig
from pushavoid_trl.perception.segmenter import SegmenterNoise
from pushavoid_trl.transforms import make_perception_transforms


def make_env(
    scenario: str = "random",
    seed: int = 0,
    *,
    noise: SegmenterNoise | None = None,
    map_cfg: GaussianMapConfig = GaussianMapConfig(),
    render_cfg: RenderConfig = RenderConfig(),
    **overrides: Any,
) -> TransformedEnv:
    """Raw orchard env (``make_orchard_env(scenario, seed, **overrides)``) + SemanticProbabilities,
    GaussianMap, GaussianRender, ProprioState and the 425-d ``observation``.

    ``noise`` / ``map_cfg`` / ``render_cfg`` configure perception (``SegmenterNoise.off()`` for exact
    classes); every other keyword goes to the env and an unknown one raises there. The segmenter
    and the map are seeded from ``seed``. The action shield and the bookkeeping transforms
    (StepCounter, RewardSum, ...) are appended by the caller.
    """
    from pushavoid_trl.envs.torchrl_env import make_orchard_env  # the env stack is heavy; import late

    base = make_orchard_env(scenario=scenario, seed=seed, **overrides)
    env = TransformedEnv(base)
    for t in make_perception_transforms(base.geom_classes, map_cfg, render_cfg, noise=noise, seed=seed):
        env.append_transform(t)
    return env
