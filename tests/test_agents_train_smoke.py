"""Every algo trains end to end on the toy env through recipes/train.py (seconds each)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

from recipes.train import train
from pushavoid_trl.algorithms.base import ConfigError
from pushavoid_trl.checkpoint import latest_checkpoint
from tests.toy_env import compose, toy_overrides, write_expert_buffer


@pytest.fixture(scope="module")
def expert_path(tmp_path_factory) -> Path:
    return write_expert_buffer(tmp_path_factory.mktemp("expert") / "buffer", n_frames=256)


def _last(csv_path: Path) -> float:
    rows = list(csv.reader(open(csv_path)))
    return float(rows[-1][1])


@pytest.mark.parametrize("algo", ["ae_td3", "td3", "ddpg", "sac", "dqn"])
def test_smoke_training_run(algo: str, tmp_path: Path, expert_path: Path):
    run_dir = tmp_path / algo
    cfg = compose(toy_overrides(algo, run_dir, expert_path))
    out = train(cfg)
    c = out["counters"]
    assert c["frames"] == 200
    assert c["episodes"] > 0
    # updates start with the batch that completes the 50 random frames: 4 batches x 50 x utd 0.5
    assert c["updates"] == 100
    assert set(out["final_eval"]) == {"return", "success", "collision", "length"}
    assert 0.0 <= out["final_eval"]["success"] <= 1.0

    ckpt = latest_checkpoint(run_dir / "checkpoints")
    state = torch.load(ckpt / "state.pt", weights_only=True)
    assert state["counters"]["frames"] == 200
    stored = {"/".join(k) if isinstance(k, tuple) else k for k in _stored_keys(ckpt / "replay_buffer" / "storage")}
    assert "observation" in stored and "next/reward" in stored
    assert not any(k.split("/")[0] in ("info", "camera", "gaussians") or k.startswith("next/info") for k in stored)

    saved = torch.load(run_dir / "actor.pt", weights_only=True)
    assert saved["algo"] == algo and saved["counters"]["frames"] == 200
    scalars = run_dir / "logs" / algo / "scalars"
    assert (scalars / "eval" / "success.csv").exists()
    assert (scalars / "episode" / "return.csv").exists()
    if algo == "ae_td3":
        assert c["bc_pretrain_steps"] == 20
        assert state["loss_module"]["bc.step_count"].item() == c["updates"] // 2  # one per actor update
        lam = _last(scalars / "train" / "lambda_bc.csv")
        assert 0 < lam <= cfg.algo.bc.lambda_0


def _stored_keys(storage_dir: Path) -> list[str]:
    return [str(p.relative_to(storage_dir).with_suffix("")) for p in storage_dir.rglob("*.memmap")]


def test_bc_pretraining_alone_copies_the_expert(tmp_path: Path, expert_path: Path):
    """BC pre-training on the toy expert (then no online updates) solves every held-out episode."""
    overrides = toy_overrides("ae_td3", tmp_path / "bc", expert_path) + [
        "algo.bc.pretrain_steps=300",
        "train.init_random_frames=1000",  # never leaves the random warm-up: no RL updates
        "train.total_frames=100",
        "eval.episodes=5",
        "buffer.size=1000",
    ]
    out = train(compose(overrides))
    assert out["counters"]["updates"] == 0
    assert out["final_eval"]["success"] == 1.0
    assert out["final_eval"]["collision"] == 0.0
    # the target actor starts from the pre-trained actor, not from its random init
    state = torch.load(latest_checkpoint(tmp_path / "bc" / "checkpoints") / "state.pt", weights_only=True)
    sd = state["loss_module"]
    online = {k[len("actor_network_params."):]: v for k, v in sd.items() if k.startswith("actor_network_params.")}
    target = {k[len("target_actor_network_params."):]: v for k, v in sd.items()
              if k.startswith("target_actor_network_params.")}
    assert online.keys() == target.keys() and online
    for k in online:
        torch.testing.assert_close(online[k], target[k])


def test_algo_bc_is_ae_td3s_pretraining_alone_with_no_env_frames(tmp_path: Path, expert_path: Path):
    """algo=bc: the ladder's BC rung. Same seed, demos and steps as AE-TD3's pre-training, so its actor is the
    one AE-TD3 starts its online phase from; it takes no env frame and no RL update."""
    out = train(compose(toy_overrides("bc", tmp_path / "bc", expert_path) + ["algo.bc.pretrain_steps=40"]))
    assert out["counters"]["frames"] == 0 and out["counters"]["updates"] == 0
    assert out["counters"]["bc_pretrain_steps"] == 40 and out["counters"]["critic_warmup_steps"] == 0
    bc = torch.load(tmp_path / "bc" / "actor.pt", weights_only=True)
    ae_dir = tmp_path / "ae"
    train(compose(toy_overrides("ae_td3", ae_dir, expert_path) + ["algo.bc.pretrain_steps=40", "train.total_frames=1"]))
    ckpts = sorted((ae_dir / "checkpoints").iterdir())
    first = torch.load(ckpts[0] / "state.pt", weights_only=True)  # written right after BC pre-training
    assert first["counters"]["bc_pretrain_steps"] == 40 and first["counters"]["frames"] == 0
    pre = {k[len("actor_network_params."):]: v for k, v in first["loss_module"].items()
           if k.startswith("actor_network_params.")}
    assert bc["algo"] == "bc" and pre
    for k, v in pre.items():
        torch.testing.assert_close(bc["actor"][k], v)


def test_smoke_multisync_collector_over_parallel_env(tmp_path: Path):
    """collector=multi: a MultiSyncCollector worker process stepping a 2-env ParallelEnv."""
    overrides = ["collector=multi", "collector.num_workers=1", "collector.envs_per_worker=2"]
    out = train(compose(toy_overrides("td3", tmp_path / "run") + overrides))
    assert out["counters"]["frames"] == 200
    assert out["counters"]["updates"] == 100
    assert out["counters"]["episodes"] > 0


@pytest.mark.parametrize("algo", ["td3", "sac", "dqn"])
def test_saved_actor_reloads_as_the_same_policy(algo: str, tmp_path: Path):
    """``load_policy`` (the evaluator's hook) rebuilds the trained actor from ``actor.pt``."""
    from torchrl.envs import ExplorationType, set_exploration_type

    from pushavoid_trl.evaluation.methods import load_policy
    from pushavoid_trl.algorithms import get_algorithm
    from recipes.utils import env_config, make_env

    cfg = compose(toy_overrides(algo, tmp_path / "run"))
    train(cfg)
    env = make_env(env_config(cfg, seed=123))
    policy = load_policy(algo, env=env, checkpoint=tmp_path / "run" / "actor.pt")
    saved = torch.load(tmp_path / "run" / "actor.pt", weights_only=True)
    reference = get_algorithm(algo).make_agent(cfg, env).eval_policy
    reference.load_state_dict(saved["actor"])
    td = env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        a = policy(td.clone())["action"]
        b = reference(td.clone())["action"]
    torch.testing.assert_close(a, b)
    assert env.action_spec.is_in(a.to(env.action_spec.dtype))  # QValueActor writes a long one-hot
    with pytest.raises(ValueError, match="not 'ddpg'"):
        load_policy("ddpg", env=env, checkpoint=tmp_path / "run" / "actor.pt")


def test_dqn_with_action_mask_never_picks_a_masked_primitive(tmp_path: Path):
    """algo.shield=true gives DQN's greedy and random picks the env's action_mask."""
    cfg = compose(toy_overrides("dqn", tmp_path / "run") + ["algo.shield=true", "train.init_random_frames=0"])
    assert cfg.algo.use_action_mask is True
    out = train(cfg)
    assert out["final_eval"]["collision"] == 0.0  # the toy env flags a masked primitive as a rigid contact
    rows = (tmp_path / "run" / "logs" / "dqn" / "scalars" / "train" / "episode_collision.csv").read_text().splitlines()
    assert rows and all(float(r.split(",")[1]) == 0.0 for r in rows)


def test_lr_plateau_is_stepped_on_success_as_a_maximum(tmp_path: Path):
    """ReduceLROnPlateau watches eval success in mode 'max': rising success keeps the rate."""
    from recipes.utils import make_scheduler

    cfg = compose(toy_overrides("td3", tmp_path / "run") + ["optim.scheduler.patience=0", "optim.scheduler.factor=0.5"])
    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1e-3)
    sched = make_scheduler(cfg, {"actor": opt})["actor"]
    sched.step(0.5)
    sched.step(0.9)  # better: no change (mode 'min' would have halved it here)
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-3)
    sched.step(0.9)  # plateau, patience 0: halve
    assert opt.param_groups[0]["lr"] == pytest.approx(5e-4)


def test_same_seed_same_run_bit_for_bit(tmp_path: Path):
    """Every random choice comes from the config seed: two runs with one seed train the same actor."""

    def actor(run: str, seed: int) -> dict:
        train(compose(toy_overrides("td3", tmp_path / run) + [f"seed={seed}"]))
        return torch.load(tmp_path / run / "actor.pt", weights_only=True)["actor"]

    a, b, c = actor("a", 3), actor("b", 3), actor("c", 4)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_papers_variant_runs_from_config_without_demos_in_the_buffer_or_warm_up(tmp_path: Path, expert_path: Path):
    cfg = compose(toy_overrides("ae_td3", tmp_path / "paper", expert_path)
                  + ["algo.demo_share=0", "algo.critic_warmup_steps=0"])
    out = train(cfg)
    assert out["counters"]["critic_warmup_steps"] == 0 and out["counters"]["updates"] == 100
    assert not (tmp_path / "paper" / "logs" / "ae_td3" / "scalars" / "pretrain" / "critic_loss.csv").exists()


def test_critic_warm_up_runs_on_the_demos_before_the_online_phase(tmp_path: Path, expert_path: Path):
    cfg = compose(toy_overrides("ae_td3", tmp_path / "warm", expert_path) + ["algo.critic_warmup_steps=30"])
    out = train(cfg)
    assert out["counters"]["critic_warmup_steps"] == 30
    rows = (tmp_path / "warm" / "logs" / "ae_td3" / "scalars" / "pretrain" / "critic_loss.csv").read_text()
    assert len(rows.splitlines()) == 1  # logged at step 0 (every 100 steps)


def test_keep_best_writes_the_best_evaluated_actor_the_starting_one_included(tmp_path: Path, expert_path: Path):
    run = tmp_path / "best"
    train(compose(toy_overrides("ae_td3", run, expert_path) + ["eval.keep_best=true", "eval.interval_frames=50"]))
    scalars = run / "logs" / "ae_td3" / "scalars" / "eval"
    read = lambda name: [(int(f), float(v)) for f, v in csv.reader(open(scalars / name))]  # noqa: E731
    evals = [(f, s, r) for (f, s), (_, r) in zip(read("success.csv"), read("return.csv"))]
    assert evals[0][0] == 0  # the pre-trained starting actor is evaluated before any env frame
    (_, fs), (_, fr) = read("final_success.csv")[-1], read("final_return.csv")[-1]
    evals.append((200, fs, fr))
    best = max(evals, key=lambda e: (e[1], e[2]))  # ties keep the earliest: a later actor must be strictly better
    best = next(e for e in evals if (e[1], e[2]) == (best[1], best[2]))
    saved = torch.load(run / "best_actor.pt", weights_only=True)
    assert saved["counters"]["frames"] == best[0]
    assert (saved["final_eval"]["success"], saved["final_eval"]["return"]) == pytest.approx((best[1], best[2]))
    # the starting actor is kept on its own too, whatever wins later (a candidate for validation)
    start = torch.load(run / "start_actor.pt", weights_only=True)
    assert start["counters"]["frames"] == 0 and start["final_eval"]["success"] == pytest.approx(evals[0][1])


def test_final_eval_reuses_the_periodic_eval_run_at_the_same_frame(tmp_path: Path, expert_path: Path, monkeypatch):
    from recipes import utils

    calls = []
    real = utils.evaluate

    def counting(cfg, env, policy):
        calls.append(1)
        return real(cfg, env, policy)

    monkeypatch.setattr(utils, "evaluate", counting)
    run = tmp_path / "td3"
    out = train(compose(toy_overrides("td3", run, expert_path)))  # interval 100 divides the 200 frames
    assert len(calls) == 2  # at 100 and 200 frames; the final eval is the one at 200, not a third run
    scalars = run / "logs" / "td3" / "scalars" / "eval"
    last = [float(v) for _, v in csv.reader(open(scalars / "return.csv"))][-1]
    assert out["final_eval"]["return"] == pytest.approx(last)
    assert torch.load(run / "actor.pt", weights_only=True)["final_eval"]["return"] == pytest.approx(last)


def test_bc_starts_from_algo_bc_init_actor_and_a_mismatched_one_is_named(tmp_path: Path, expert_path: Path):
    """algo.bc.init_actor: BC pre-training starts from that actor's weights (fine-tuning) instead of a fresh one;
    with no BC step the saved actor is that actor. An actor that does not fit is refused, naming the key."""
    first = train(compose(toy_overrides("bc", tmp_path / "a", expert_path) + ["algo.bc.pretrain_steps=20"]))
    assert first["counters"]["bc_pretrain_steps"] == 20
    init = tmp_path / "a" / "actor.pt"
    train(compose(toy_overrides("bc", tmp_path / "b", expert_path)
                  + [f"algo.bc.init_actor={init}", "algo.bc.pretrain_steps=0"]))
    a, b = (torch.load(tmp_path / d / "actor.pt", weights_only=True)["actor"] for d in ("a", "b"))
    fresh = train(compose(toy_overrides("bc", tmp_path / "c", expert_path) + ["algo.bc.pretrain_steps=0"]))
    c = torch.load(tmp_path / "c" / "actor.pt", weights_only=True)["actor"]
    assert fresh["counters"]["bc_pretrain_steps"] == 0
    assert all(torch.equal(a[k], b[k]) for k in a) and not all(torch.equal(a[k], c[k]) for k in a)
    dqn = Path(__file__).resolve().parents[1] / "assets" / "checkpoints" / "dqn.pt"
    with pytest.raises(ConfigError, match="algo.bc.init_actor=.*does not fit"):
        train(compose(toy_overrides("bc", tmp_path / "d", expert_path) + [f"algo.bc.init_actor={dqn}"]))
    with pytest.raises(ConfigError, match="algo.bc.init_actor='no/such.pt'"):
        train(compose(toy_overrides("bc", tmp_path / "e", expert_path) + ["algo.bc.init_actor=no/such.pt"]))
