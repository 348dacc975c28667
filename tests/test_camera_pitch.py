"""A pitched eye-in-hand camera (``camera_pitch_deg``): it sees into the finger cage, and the demos and actors
made with it carry it, so that nothing is cloned from, or run on, another camera's observations."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from torchrl.data import Bounded

import pushavoid_trl
from pushavoid_trl.algorithms import ConfigError, td3
from pushavoid_trl.algorithms.ae_td3 import DEMO_CAMERA_FILE, check_expert_paths
from pushavoid_trl.envs import make_orchard_env
from tests.test_camera_cage_view import _camera_ray_points, _points_in_detector

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _view_axis(env) -> np.ndarray:
    return -np.asarray(env.physics.bind(env.task.camera.camera).xmat).reshape(3, 3)[:, 2]


def test_a_camera_pitched_30_deg_looks_30_deg_down_and_its_rays_pass_through_the_finger_cage():
    shipped, pitched = make_orchard_env("multi_flexible", seed=0), make_orchard_env(
        "multi_flexible", seed=0, camera_pitch_deg=30.0)
    shipped.reset(), pitched.reset()
    a, b = _view_axis(shipped), _view_axis(pitched)
    assert math.degrees(math.acos(float(np.clip(a @ b, -1.0, 1.0)))) == pytest.approx(30.0, abs=1e-6)
    wrist_up = np.asarray(pitched.physics.bind(pitched.task.arm.camera_mount).xmat).reshape(3, 3)[:, 2]
    assert b @ wrist_up < a @ wrist_up  # down, not up
    np.testing.assert_allclose(pitched.physics.bind(pitched.task.camera.camera).xpos,
                               shipped.physics.bind(shipped.task.camera.camera).xpos)  # same bracket
    depths = np.linspace(0.0, 0.6, 601)
    rays = _points_in_detector(pitched, _camera_ray_points(pitched, depths)).reshape(-1, depths.size).any(axis=1)
    assert rays.sum() >= 40, f"only {int(rays.sum())} of {rays.size} pixel rays pass through the cage"
    assert not _points_in_detector(shipped, _camera_ray_points(shipped, depths)).any()
    shipped.close(), pitched.close()


@pytest.mark.parametrize("bad", [-5.0, 61.0, float("nan"), True, "30"])
def test_a_camera_pitch_out_of_range_is_named(bad):
    with pytest.raises(ValueError, match="camera_pitch_deg"):
        make_orchard_env("single_flexible", seed=0, camera_pitch_deg=bad)


def test_an_actor_trained_on_a_pitched_camera_gets_that_camera_and_refuses_another(tmp_path):
    from pushavoid_trl.checkpoint import save_actor
    from pushavoid_trl.evaluation.methods import checkpoint_env_options, load_actor
    from tests.test_cage_sensor import _actor_cfg

    actor = td3.make_actor(_actor_cfg(False), 425, Bounded(-1.0, 1.0, (8,)))
    path = save_actor(tmp_path / "actor.pt", actor.state_dict(), algo="bc",
                      config={"algo": {"name": "bc", "previous_primitive": True},
                              "model": {"num_cells": [32, 32], "activation": "relu"},
                              "env": {"camera_pitch_deg": 30.0}})
    assert checkpoint_env_options(path) == {"camera_pitch_deg": 30.0}
    env = pushavoid_trl.make_env("single_flexible", seed=0)
    with pytest.raises(ValueError, match=r"camera_pitch_deg=30.*make_env\(\.\.\., camera_pitch_deg=30\)"):
        load_actor(path, env)
    env.close()
    env = pushavoid_trl.make_env("single_flexible", seed=0, **checkpoint_env_options(path))
    load_actor(path, env)
    env.close()


def test_demos_seen_with_another_camera_are_refused_naming_both_pitches(tmp_path):
    from recipes.collect_expert import write_demo_camera
    from tests.test_agents_demo_mix import _demo_folder
    from tests.toy_env import compose, toy_overrides

    write_demo_camera(tmp_path / "demos", 30.0)  # what collect() writes into its out_dir first
    assert json.loads((tmp_path / "demos" / DEMO_CAMERA_FILE).read_text()) == {"camera_pitch_deg": 30.0}
    demos = _demo_folder(tmp_path / "demos")
    with pytest.raises(ConfigError, match=r"camera_pitch_deg=30.*this run's camera_pitch_deg=0"):
        check_expert_paths(compose(toy_overrides("bc", tmp_path / "run", demos)))
    check_expert_paths(compose(toy_overrides("bc", tmp_path / "run", demos) + ["env.camera_pitch_deg=30.0"]))
    with pytest.raises(ConfigError, match=r"out_dir=.*camera_pitch_deg=30.*camera_pitch_deg=0"):
        write_demo_camera(tmp_path / "demos", 0.0)  # a resumed collection with another camera
    legacy = _demo_folder(tmp_path / "legacy")  # written before the option: the shipped mount
    with pytest.raises(ConfigError, match=r"dagger_paths\[0\].*camera_pitch_deg=0.*this run's camera_pitch_deg=30"):
        check_expert_paths(compose(toy_overrides("bc", tmp_path / "run", demos)
                                   + ["env.camera_pitch_deg=30.0", f"algo.bc.dagger_paths=[{legacy}]"]))


def test_a_collection_with_a_bad_camera_pitch_is_refused_before_it_records_a_camera(tmp_path):
    from omegaconf import OmegaConf

    from recipes.collect_expert import collect

    cfg = OmegaConf.load("recipes/conf/collect_expert.yaml")
    cfg.pop("hydra")
    cfg.update({"out_dir": str(tmp_path / "demos"), "camera_pitch_deg": 90.0})
    with pytest.raises(ValueError, match=r"camera_pitch_deg must be .* got 90"):
        collect(cfg)
    assert not (tmp_path / "demos" / DEMO_CAMERA_FILE).exists()


@pytest.mark.parametrize("bad", ["'thirty'", "90.0"])
def test_a_training_run_with_a_bad_camera_pitch_is_refused_naming_the_env_key(tmp_path, bad):
    from tests.test_agents_demo_mix import _demo_folder
    from tests.toy_env import compose, toy_overrides

    demos = _demo_folder(tmp_path / "demos")
    with pytest.raises(ConfigError, match=r"env\.camera_pitch_deg must be a number of degrees"):
        check_expert_paths(compose(toy_overrides("bc", tmp_path / "run", demos) + [f"env.camera_pitch_deg={bad}"]))
