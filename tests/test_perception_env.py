"""The perception chain as TorchRL transforms on a tiny EnvBase over the plain MuJoCo scene."""
import pytest
import torch
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from pushavoid_trl.gaussians import GaussianMapConfig, RenderConfig
from pushavoid_trl.perception.segmenter import SegmenterNoise
from pushavoid_trl.transforms import PROPRIO_SLOTS, make_perception_transforms
from tests.mujoco_scene import FRUIT_CENTER, Scene, SceneCameraEnv

SMALL = GaussianMapConfig(capacity=2048, max_new_per_frame=512)


def make_env(noise=None, seed=0, max_steps=50):
    scene = Scene()
    env = TransformedEnv(SceneCameraEnv(scene, max_steps=max_steps))
    for t in make_perception_transforms(scene.geom_classes, SMALL, RenderConfig(), noise=noise, seed=seed):
        env.append_transform(t)
    return env


def test_check_env_specs_passes_on_the_full_transformed_env():
    env = make_env()
    check_env_specs(env, seed=0)
    spec = env.observation_spec
    assert spec["observation"].shape == (425,)
    assert spec["gaussian_obs"].shape == (4, 10, 10)
    assert spec["proprio"].shape == (25,)
    assert spec["gaussians", "mean"].shape == (2048, 3)
    assert spec["camera", "sem_probs"].shape == (40, 64, 4)
    assert "gaussian_obs_flat" not in spec.keys(True, True)


def test_rollout_observation_is_finite_and_reset_clears_the_map():
    env = make_env(noise=SegmenterNoise())
    td = env.rollout(6, break_when_any_done=False)
    assert td["next", "observation"].shape == (6, 425)
    assert torch.isfinite(td["next", "observation"]).all()
    frames = td["next", "gaussians", "frame"][:, 0]
    assert frames.tolist() == [2, 3, 4, 5, 6, 7]
    reset = env.reset()
    assert int(reset["gaussians", "frame"]) == 1
    assert int(reset["gaussians", "hits"].max()) == 1  # only the reset frame is in the map
    obs = reset["observation"]
    assert torch.equal(obs[:400], reset["gaussian_obs"].flatten())
    assert torch.equal(obs[400:], reset["proprio"])


def test_proprio_slots_hold_the_documented_quantities():
    env = make_env(noise=SegmenterNoise.off())
    td = env.reset()
    p = td["proprio"]
    assert sum(s.stop - s.start for s in PROPRIO_SLOTS.values()) == 25
    assert torch.equal(p[PROPRIO_SLOTS["ee_pos"]], td["arm", "ee_pos"])
    assert torch.equal(p[PROPRIO_SLOTS["ee_quat"]], td["arm", "ee_quat"])
    fruit = p[PROPRIO_SLOTS["fruit_pos"]]
    assert float((fruit - torch.tensor(FRUIT_CENTER)).norm()) < 0.01
    assert p[PROPRIO_SLOTS["fruit_visible"]] == 1
    assert torch.allclose(p[PROPRIO_SLOTS["fruit_rel"]], fruit - td["arm", "ee_pos"])
    assert torch.equal(p[PROPRIO_SLOTS["phase"]], torch.tensor([1.0, 0, 0, 0]))
    # ee (at the camera, x=0.2) to the nearest flexible branch surface (x=0.55-0.02) and the rigid
    # one (x=0.75-0.035), clipped to d_max = 1
    d_soft, d_rigid = float(p[PROPRIO_SLOTS["d_soft"]]), float(p[PROPRIO_SLOTS["d_rigid"]])
    assert 0.3 < d_soft < 0.4 and 0.5 < d_rigid < 0.6 and d_soft < d_rigid


def test_same_seed_same_observations():
    outs = []
    for seed in (5, 5, 6):
        torch.manual_seed(0)  # the random actions of rollout()
        outs.append(make_env(noise=SegmenterNoise(), seed=seed).rollout(3, break_when_any_done=False))
    assert torch.equal(outs[0]["next", "observation"], outs[1]["next", "observation"])
    assert not torch.equal(outs[0]["next", "observation"], outs[2]["next", "observation"])


def test_partial_reset_in_a_batched_env_keeps_the_other_maps():
    env = TransformedEnv(SerialEnv(2, lambda: SceneCameraEnv(Scene(), max_steps=50)))
    for t in make_perception_transforms(Scene().geom_classes, SMALL):
        env.append_transform(t)
    check_env_specs(env, seed=0)  # specs hold with a batch of 2 envs and perception batched in the parent
    td = env.reset()
    for _ in range(2):
        td = env.step(td.set("action", torch.zeros(2, 3)))["next"]
    assert td["gaussians", "frame"][:, 0].tolist() == [3, 3]
    reset = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
    assert reset["gaussians", "frame"][:, 0].tolist() == [1, 3]
    env.close()
