"""Paired trials: the same trial seed gives the same scene *and* the same detector noise and map subsampling."""
from __future__ import annotations

import pytest
import torch

import pushavoid_trl
from pushavoid_trl.evaluation.seeding import seed_pipeline, seeded_components

pytestmark = pytest.mark.usefixtures("one_torch_thread")

KEYS = ("observation", ("camera", "sem_probs"), ("gaussians", "mean"))


def _trial(env, seed: int, reseed=seed_pipeline, steps: int = 3) -> list[dict]:
    reseed(env, seed)
    td = env.reset()
    out = [{k: td[k].clone() for k in KEYS}]
    pref = torch.full((8,), -1.0)
    pref[4] = 1.0  # +z: the same actions every run
    for _ in range(steps):
        td["action"] = pref.clone()
        td = env.step(td)["next"]
        out.append({k: td[k].clone() for k in KEYS})
    return out


def _same(a: list[dict], b: list[dict]) -> bool:
    return all(torch.equal(x[k], y[k]) for x, y in zip(a, b) for k in KEYS)


@pytest.fixture(scope="module")
def env():
    e = pushavoid_trl.make_env("single_flexible", seed=0)  # the default detector noise
    yield e
    e.close()


def test_two_runs_of_the_same_trial_give_identical_observations(env):
    first = _trial(env, 3)
    other = _trial(env, 4)
    again = _trial(env, 3)
    assert _same(first, again)
    assert not _same(first, other)


def test_reseeding_only_the_scene_would_not_repeat_the_noise(env):
    first = _trial(env, 3)
    scene_only = _trial(env, 3, reseed=lambda e, s: e.set_seed(s))  # what evaluation used to do
    assert not _same(first, scene_only)  # same scene, other detector noise: the test above is not vacuous


def test_the_segmenter_and_the_map_are_both_reseeded(env):
    names = [type(c).__name__ for c in seeded_components(env)]
    assert names == ["SimSegmenter", "GaussianMap"], names
    with pytest.raises(TypeError, match="seed"):
        seed_pipeline(env, 1.5)
