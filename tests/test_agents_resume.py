"""A run killed with SIGKILL continues from its last checkpoint with the same counters."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from pushavoid_trl.checkpoint import latest_checkpoint
from tests.toy_env import toy_overrides, write_expert_buffer

ROOT = Path(__file__).resolve().parents[1]


def _cmd(run_dir: Path, expert: Path, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "recipes.train",
        *toy_overrides("ae_td3", run_dir, expert),
        "train.frames_per_batch=25",
        "checkpoint.interval_frames=50",
        "eval.interval_frames=100000",
        "eval.episodes=1",
        "buffer.size=5000",
        *extra,
    ]


def _buffer_len(ckpt: Path) -> int:
    return json.loads((ckpt / "replay_buffer" / "storage" / "storage_metadata.json").read_text())["len"]


def _adam_steps(opt_state: dict) -> set[int]:
    return {int(s["step"]) for s in opt_state["state"].values()}


def test_resume_after_sigkill_continues_counters_buffer_and_optimisers(tmp_path: Path):
    expert = write_expert_buffer(tmp_path / "expert", n_frames=128)
    run_dir = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HYDRA_FULL_ERROR": "1"}
    first = subprocess.Popen(
        _cmd(run_dir, expert, "train.total_frames=1000000"), cwd=ROOT, env=env,
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            ckpt = latest_checkpoint(run_dir / "checkpoints")
            if ckpt is not None and int(ckpt.name.split("_")[1]) >= 150:
                break
            assert first.poll() is None, first.stderr.read()
            time.sleep(0.05)
        else:
            raise AssertionError("no checkpoint past 150 frames within 90 s")
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    assert first.returncode == -signal.SIGKILL

    ckpt = latest_checkpoint(run_dir / "checkpoints")
    saved = torch.load(ckpt / "state.pt", weights_only=True)
    frames, updates = saved["counters"]["frames"], saved["counters"]["updates"]
    assert frames >= 150 and updates > 0
    assert _buffer_len(ckpt) == frames
    warmup = saved["counters"]["critic_warmup_steps"]  # the critic warm-up on the demos steps the critic's Adam
    assert warmup == 500
    assert _adam_steps(saved["optimizers"]["critic"]) == {updates + warmup}

    target = frames + 100
    second = subprocess.run(
        _cmd(run_dir, expert, "resume=true", f"train.total_frames={target}"), cwd=ROOT, env=env,
        capture_output=True, text=True, timeout=120,
    )
    assert second.returncode == 0, second.stderr[-3000:]
    m = re.search(r"resumed from .*frames=(\d+) updates=(\d+) episodes=(\d+) buffer=(\d+)", second.stdout)
    assert m, second.stdout[-2000:]
    assert (int(m[1]), int(m[2]), int(m[4])) == (frames, updates, frames)
    assert int(m[3]) == saved["counters"]["episodes"]

    final = torch.load(latest_checkpoint(run_dir / "checkpoints") / "state.pt", weights_only=True)
    c = final["counters"]
    assert c["frames"] == target
    assert c["process_start_frames"] == frames  # continued, did not start over
    assert c["bc_pretrain_steps"] == saved["counters"]["bc_pretrain_steps"] == 20
    assert c["updates"] == updates + 50  # 100 more frames x utd 0.5
    # optimiser state carried over: Adam's step counts every update of both processes
    assert _adam_steps(final["optimizers"]["critic"]) == {c["updates"] + warmup}  # warm-up ran once
    assert c["critic_warmup_steps"] == warmup
    assert _adam_steps(final["optimizers"]["actor"]) == {c["updates"] // 2}
    assert final["loss_module"]["bc.step_count"].item() == c["updates"] // 2
    assert _buffer_len(latest_checkpoint(run_dir / "checkpoints")) == target
    # BC pre-training ran once: its log has the single row written at step 0
    rows = (run_dir / "logs" / "ae_td3" / "scalars" / "pretrain" / "bc_error.csv").read_text().splitlines()
    assert len(rows) == 1
    # the actor names the code of both processes, each with the frame it started from
    from pushavoid_trl.checkpoint import git_revision, load_actor_file

    actor = load_actor_file(run_dir / "actor.pt")
    assert [r["from_frames"] for r in actor["git_revisions"]] == [0, frames]
    assert actor["git_revision"] == actor["git_revisions"][-1]["git_revision"] == git_revision()
