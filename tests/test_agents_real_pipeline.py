"""AE-TD3 on the real pipeline (``make_env_from_config``: 425-d observation, shield on), from a fresh clone's
state: ``algo.bc.expert_path`` is missing, so the recipe collects its own (tiny) demo set first."""
from __future__ import annotations

import math
from pathlib import Path

import pandas as pd
import pytest
import torch

pytest.importorskip("dm_control")

from pushavoid_trl.checkpoint import load as ckpt_load, load_actor_file  # noqa: E402
from recipes.train import train  # noqa: E402
from tests.toy_env import compose  # noqa: E402


def test_ae_td3_collects_its_demos_and_trains_on_the_real_pipeline(tmp_path: Path):
    expert = tmp_path / "data" / "expert"
    cfg = compose([
        "algo=ae_td3", "preset=smoke", "progress=false", "num_threads=1", f"run_dir={tmp_path / 'run'}",
        "env.max_steps=25", "train.total_frames=200", "eval.episodes=1", "scenario=single_flexible",
        f"algo.bc.expert_path={expert}", "algo.bc.collect_episodes=1", "algo.bc.collect_only_successful=false",
        "algo.bc.pretrain_steps=20", "checkpoint.keep=10",
    ])
    assert cfg.env.factory == "pushavoid_trl.pipeline.make_env_from_config" and cfg.algo.shield
    out = train(cfg)
    # the demos were collected through the full pipeline and cached where expert_path points
    assert (expert / "buffer" / "storage").is_dir() and (expert / "episodes.csv").exists()
    assert out["counters"]["frames"] == 200 and out["counters"]["updates"] > 0
    logs = tmp_path / "run" / "logs" / "ae_td3" / "scalars"
    for name in ("train/loss_qvalue", "train/loss_actor"):
        df = pd.read_csv(logs / f"{name}.csv", header=None)
        assert len(df) and df[1].map(math.isfinite).all(), name
    # exploration changes the primitive on about algo.exploration.switch_eps (0.05) of the policy's steps, plus noise flips
    frac = pd.read_csv(logs / "train" / "explore_switch_frac.csv", header=None)[1]
    assert frac.between(0.0, 1.0).all() and 0.0 < frac[frac.index >= 1].mean() < 0.4, frac.tolist()
    # the actor's weights move in the online phase: the post-BC checkpoint (frames 0) against the final actor
    first = ckpt_load(tmp_path / "run" / "checkpoints" / f"frames_{0:012d}" / "state.pt")
    final = load_actor_file(tmp_path / "run" / "actor.pt")
    before = [v for k, v in first["loss_module"].items() if k.startswith("actor_network_params")]
    after = [v for k, v in final["actor"].items() if v.is_floating_point()]
    assert sum(b.numel() for b in before) == sum(a.numel() for a in after)
    assert sum((b.flatten() - a.flatten()).abs().sum() for b, a in zip(sorted(before, key=torch.numel),
                                                                         sorted(after, key=torch.numel))) > 0


def test_committed_ae_td3_actor_loads_and_runs_one_evaluation_episode():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    import pushavoid_trl
    from pushavoid_trl.modules import load_policy

    ckpt = Path(__file__).resolve().parents[1] / "assets" / "checkpoints" / "ae_td3.pt"
    saved = load_actor_file(ckpt)
    assert saved["algo"] == "ae_td3" and "git_revision" in saved
    env = pushavoid_trl.make_env("single_flexible", seed=1000003, max_steps=20, shield=True, action="preference")
    try:
        policy = load_policy("ae_td3", env=env, checkpoint=ckpt)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            r = env.rollout(20, policy, break_when_any_done=True)
    finally:
        env.close()
    assert r["observation"].shape[-1] == 425 and 1 <= r.shape[0] <= 20
    assert torch.isfinite(r["action"]).all() and r["action"].abs().max() <= 1.0
    assert torch.isfinite(r["next", "reward"]).all()


def test_collector_env_drops_the_map_and_camera_and_steps_exactly_as_the_full_env():
    """A collector's env leaves out ``pipeline.ROLLOUT_EXCLUDED_KEYS`` (the 2.8 MB-a-frame map, the camera
    frames): their transforms keep that state, so every other key of every step is unchanged."""
    from torchrl.envs.utils import step_mdp

    from pushavoid_trl.pipeline import ROLLOUT_EXCLUDED_KEYS
    from recipes import utils

    cfg = compose(["algo=td3", "preset=smoke", "scenario=hybrid", "env.max_steps=25", "collector.envs_per_worker=2",
                   "progress=false"])
    full = utils.make_env({**utils.env_config(cfg, 3), "num_envs": 2})
    lean = utils.make_env_fn(cfg, 3)()
    gen = torch.Generator().manual_seed(0)
    tds = [full.reset(), lean.reset()]
    for step in range(6):
        action = torch.rand(2, 8, generator=gen) * 2 - 1
        outs = []
        for i, env in enumerate((full, lean)):
            tds[i]["action"] = action.clone()
            outs.append(env.step(tds[i]))
            tds[i] = step_mdp(outs[-1])
        a, b = outs
        for key in ROLLOUT_EXCLUDED_KEYS:
            assert key in a.keys() and key in a["next"].keys()
            assert key not in b.keys() and key not in b["next"].keys(), key
        kept = set(b.keys(True, True))
        assert kept and kept <= set(a.keys(True, True))
        for key in kept:
            assert torch.equal(a[key], b[key]), (step, key)
    full.close()
    lean.close()
