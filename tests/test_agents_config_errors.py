"""Wrong config fails at start with a message naming the key."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException, MissingConfigException

from recipes.train import train
from recipes.utils import ConfigError, validate_config
from tests.toy_env import compose, toy_overrides

ROOT = Path(__file__).resolve().parents[1]


def _cfg(tmp_path: Path, *extra: str, algo: str = "td3"):
    return compose(toy_overrides(algo, tmp_path / "run", tmp_path / "expert") + list(extra))


def test_unknown_algo_group_is_named(tmp_path: Path):
    with pytest.raises(MissingConfigException, match="algo/ppo"):
        compose(["algo=ppo"])


def test_unknown_algo_name_is_named(tmp_path: Path):
    with pytest.raises(ConfigError, match="algo.name='ppo'"):
        validate_config(_cfg(tmp_path, "algo.name=ppo"))


def test_negative_batch_size_is_named(tmp_path: Path):
    with pytest.raises(ConfigError, match=r"optim\.batch_size.*-8"):
        train(_cfg(tmp_path, "optim.batch_size=-8"))
    assert not (tmp_path / "run").exists()  # failed before anything was built or written


def test_missing_expert_buffer_for_ae_td3_is_named(tmp_path: Path):
    with pytest.raises(ConfigError, match=r"algo\.bc\.expert_path=.*does not exist"):
        train(_cfg(tmp_path, "algo.bc.collect_episodes=0", algo="ae_td3"))


def test_unknown_key_is_named(tmp_path: Path):
    with pytest.raises(ConfigCompositionException, match="optim.bach_size"):
        _cfg(tmp_path, "optim.bach_size=32")


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("buffer.size=0", "buffer.size"),
        ("optim.gamma=1.5", "optim.gamma"),
        ("collector.type=gossip", "collector.type"),
        ("logger.backend=wandb", "logger.backend"),
        ("env.factory=no.such.module.make", "env.factory"),
        ("train.frames_per_batch=0", "train.frames_per_batch"),
        ("optim.lr=-1e-3", "optim.lr"),
    ],
)
def test_bad_values_are_named(tmp_path: Path, override: str, key: str):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate_config(_cfg(tmp_path, override))


@pytest.mark.parametrize(("override", "key"), [("algo.bc.criterion=huber", "algo.bc.criterion"),
                                             ("algo.bc.temperature=0.0", "algo.bc.temperature"),
                                             ("algo.bc.gripper_weight=-1.0", "algo.bc.gripper_weight")])
def test_bad_bc_criterion_values_are_named(tmp_path: Path, override: str, key: str):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate_config(_cfg(tmp_path, override, algo="ae_td3"))


@pytest.mark.parametrize("override", ["algo.primitive_history=0", "algo.primitive_history=2.5",
                                      "algo.primitive_history=-3"])
def test_a_bad_primitive_history_is_named(tmp_path: Path, override: str):
    with pytest.raises(ConfigError, match=r"algo\.primitive_history must be"):
        validate_config(_cfg(tmp_path, override, algo="ae_td3"))


def test_a_primitive_history_without_the_previous_primitive_is_named(tmp_path: Path):
    with pytest.raises(ConfigError, match=r"algo\.primitive_history=4 needs algo\.previous_primitive=true"):
        validate_config(_cfg(tmp_path, "algo.primitive_history=4", "algo.previous_primitive=false", algo="ae_td3"))


def test_cli_reports_the_bad_key_and_exits_nonzero(tmp_path: Path):
    cmd = [sys.executable, "-m", "recipes.train", *toy_overrides("td3", tmp_path / "run"), "optim.batch_size=-1"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HYDRA_FULL_ERROR": "1"}
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "optim.batch_size must be" in proc.stderr


def test_paper_preset_is_table_1():
    cfg = compose(["algo=td3", "preset=paper"])
    assert cfg.optim.batch_size == 1024
    assert cfg.buffer.size == 1_000_000
    assert cfg.optim.lr == 1e-3
    assert cfg.optim.gamma == 0.99
    assert cfg.train.total_episodes == 1500
    assert cfg.env.max_steps == 600
    assert (cfg.algo.policy_noise, cfg.algo.noise_clip, cfg.algo.actor_delay) == (0.2, 0.5, 2)
    assert list(cfg.model.num_cells) == [512, 512] and cfg.model.activation == "relu"
    assert cfg.train.utd_ratio == 1.0


@pytest.mark.parametrize("algo", ["ae_td3", "td3", "ddpg", "sac", "dqn"])
@pytest.mark.parametrize("preset", ["paper", "cpu", "smoke"])
def test_every_algo_and_preset_composes(algo: str, preset: str):
    cfg = compose([f"algo={algo}", f"preset={preset}"])
    assert cfg.algo.name == algo
    assert cfg.optim.batch_size > 0


def test_tensorboard_without_the_package_is_named(tmp_path: Path):
    import importlib.util

    if importlib.util.find_spec("tensorboard") is not None:
        pytest.skip("tensorboard is installed here")
    with pytest.raises(ConfigError, match="logger.backend='tensorboard'"):
        validate_config(_cfg(tmp_path, "logger.backend=tensorboard"))


def test_fresh_run_into_a_used_run_dir_is_refused(tmp_path: Path):
    train(_cfg(tmp_path))
    with pytest.raises(ConfigError, match="resume=true"):
        train(_cfg(tmp_path))
