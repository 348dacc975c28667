"""Scale and faults: the recipe on RayCollector, and a collection worker killed mid-run."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pushavoid_trl.checkpoint import latest_checkpoint
from tests.toy_env import toy_overrides, write_expert_buffer

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "HYDRA_FULL_ERROR": "1"}


def test_train_recipe_runs_ae_td3_on_ray_collector_with_two_local_workers(tmp_path: Path):
    pytest.importorskip("ray", reason="the [distributed] extra (ray) is not installed")
    expert = write_expert_buffer(tmp_path / "expert", n_frames=64)
    out = subprocess.run(
        [sys.executable, "-m", "recipes.train", *toy_overrides("ae_td3", tmp_path / "run", expert), "collector=ray",
         "collector.num_workers=2", "train.total_frames=200"],
        cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=240,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert (tmp_path / "run" / "actor.pt").is_file()
    frames = [int(m) for m in re.findall(r"^\s*frames: (\d+)$", out.stdout, flags=re.M)]
    assert frames and frames[0] >= 200, out.stdout[-1500:]


def _children(pid: int) -> list[int]:
    import psutil

    return [c.pid for c in psutil.Process(pid).children(recursive=True)]


def test_killed_parallel_env_worker_gives_a_clear_error_and_a_checkpoint(tmp_path: Path):
    pytest.importorskip("psutil")
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "recipes.train", *toy_overrides("td3", run_dir), "collector.envs_per_worker=2",
         "train.total_frames=1000000", "train.frames_per_batch=20", "checkpoint.interval_frames=40",
         "eval.interval_frames=100000000", "eval.episodes=0"],
        cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while latest_checkpoint(run_dir / "checkpoints") is None:
            assert proc.poll() is None, proc.stderr.read()[-3000:]
            assert time.monotonic() < deadline, "no checkpoint within 120 s"
            time.sleep(0.1)
        before = latest_checkpoint(run_dir / "checkpoints")
        workers = _children(proc.pid)
        assert workers, "the ParallelEnv workers were not found"
        time.sleep(0.5)
        killed_at = time.time()
        os.kill(workers[-1], signal.SIGKILL)
        _, err = proc.communicate(timeout=60)  # it must not hang
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    assert "collection worker died" in err and "worker" in err and "exit code" in err, err[-2000:]
    after = latest_checkpoint(run_dir / "checkpoints")
    assert int(after.name.split("_")[1]) >= int(before.name.split("_")[1])
    assert (after / "state.pt").stat().st_mtime >= killed_at, "no checkpoint was written after the worker died"


def test_evaluation_fans_episodes_out_over_ray_with_the_same_records(tmp_path: Path):
    pytest.importorskip("ray", reason="the [distributed] extra (ray) is not installed")
    import ray
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from pushavoid_trl.evaluation.runner import run_evaluation

    def config(*overrides):
        with initialize_config_dir(config_dir=str(ROOT / "recipes" / "conf"), version_base="1.3"):
            return OmegaConf.to_container(compose(config_name="evaluate", overrides=list(overrides)), resolve=True)

    common = ("trials=2", "methods=[ae_td3,rrt_connect]", "scenarios=[rigid,hybrid]", "video=false",
              "episode_fn=tests._fake_episodes:fake_episode")
    try:
        run_evaluation(config(*common, "workers=2", "backend=ray"), tmp_path / "ray")
    finally:
        ray.shutdown()
    run_evaluation(config(*common), tmp_path / "inproc")
    assert (tmp_path / "ray" / "records.csv").read_text() == (tmp_path / "inproc" / "records.csv").read_text()
    assert (tmp_path / "ray" / "figure12.png").is_file()
