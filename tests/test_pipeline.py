"""The whole pipeline of make_env: specs, and the shield working on the map the robot perceives itself."""
from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

import pushavoid_trl
from pushavoid_trl.perception.segmenter import SegmenterNoise
from pushavoid_trl.testing.policies import FruitSeekingRandomPreferences


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("action", ["preference", "index"])
def test_make_env_passes_check_env_specs_with_the_425_observation(action):
    env = pushavoid_trl.make_env("hybrid", seed=0, action=action)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td["observation"].shape == (425,) and torch.isfinite(td["observation"]).all()
    assert td["action_mask"].shape == (8,)
    if action == "preference":
        assert env.action_spec.shape == (8,)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["rigid", "hybrid"])
def test_shield_on_the_perceived_map_prevents_every_rigid_contact_that_the_unshielded_run_makes(scenario):
    hits = {}
    for shield in (False, True):
        env = pushavoid_trl.make_env(scenario, seed=0, shield=shield, noise=SegmenterNoise.off())
        r = env.rollout(300, FruitSeekingRandomPreferences(1), break_when_any_done=False)
        hits[shield] = int(r["next", "info", "rigid_contact"].sum())
        assert torch.isfinite(r["next", "observation"]).all()
        if shield:
            assert r["next", "shield", "overridden"].any()
        env.close()
    assert hits[False] > 0, "the unshielded run never touched a rigid branch: the test could not fail"
    assert hits[True] == 0, hits
