"""pushavoid_trl.make_env: the orchard env + perception passes check_env_specs, obs (425,)."""
import torch
from torchrl.envs.utils import check_env_specs

import pushavoid_trl
from pushavoid_trl.perception.segmenter import SegmenterNoise
from pushavoid_trl.transforms import PROPRIO_SLOTS


def test_make_env_passes_check_env_specs_with_a_425_observation():
    env = pushavoid_trl.make_env("hybrid", seed=0)
    check_env_specs(env, seed=0)
    assert env.observation_spec["observation"].shape == (425,)
    td = env.rollout(3, break_when_any_done=False)
    assert td["next", "observation"].shape == (3, 425)
    assert torch.isfinite(td["next", "observation"]).all()
    env.close()


def test_make_env_fruit_estimate_is_close_to_the_privileged_position():
    env = pushavoid_trl.make_env("single_flexible", seed=0, noise=SegmenterNoise.off())
    td = env.reset()
    p = td["proprio"]
    assert p[PROPRIO_SLOTS["fruit_visible"]] == 1
    assert float((p[PROPRIO_SLOTS["fruit_pos"]] - td["info", "fruit_pos"]).norm()) < 0.01
    env.close()
