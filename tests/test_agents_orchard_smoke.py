"""recipes/train.py drives the real MuJoCo orchard env (through a stand-in front end, see
tests/orchard_standin.py) and keeps camera/* and info/* out of the replay buffer."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("dm_control")

from recipes.train import train  # noqa: E402
from pushavoid_trl.checkpoint import latest_checkpoint  # noqa: E402
from tests.toy_env import compose  # noqa: E402


@pytest.mark.parametrize("algo", ["td3", "dqn"])
def test_short_training_run_on_the_orchard_env(algo: str, tmp_path: Path):
    cfg = compose([
        f"algo={algo}", "preset=smoke", "progress=false", "num_threads=1", f"run_dir={tmp_path / 'run'}",
        "env.factory=tests.orchard_standin.make_orchard_standin_env", "env.max_steps=20",
        "train.total_frames=100", "eval.episodes=1", "scenario=single_flexible",
    ])
    out = train(cfg)
    assert out["counters"]["frames"] == 100
    assert out["counters"]["updates"] == 50
    assert out["counters"]["episodes"] >= 4  # 20-step cap
    assert out["final_eval"]["length"] <= 20
    storage = latest_checkpoint(tmp_path / "run" / "checkpoints") / "replay_buffer" / "storage"
    stored = {str(p.relative_to(storage)) for p in storage.rglob("*.memmap")}
    assert "observation.memmap" in stored and "next/reward.memmap" in stored
    assert not any(k.startswith(("camera", "info", "next/camera", "next/info")) for k in stored)
