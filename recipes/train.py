"""Train one agent (ae_td3 | td3 | ddpg | sac | dqn, or bc: BC pre-training alone) on the orchard pipeline.

    python -m recipes.train algo=ae_td3 preset=cpu scenario=random seed=0
    python -m recipes.train algo=td3 preset=paper collector=multi
    python -m recipes.train ... resume=true          # continue the same run_dir after a kill

Reads top to bottom like torchrl's sota-implementations/td3: build everything from config,
optionally resume, BC pre-training (ae_td3, bc; bc stops there), then collect -> store -> update -> evaluate ->
checkpoint until the frame or episode budget is spent.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from pathlib import Path

if __package__ in (None, ""):  # `python recipes/train.py`: make `recipes` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hydra
import numpy as np
import torch
import tqdm
from omegaconf import DictConfig, OmegaConf

from pushavoid_trl import checkpoint as ckpt_io
from pushavoid_trl.algorithms import get_algorithm, params
from pushavoid_trl.algorithms.ae_td3 import (hard_sync_target_actor, load_bc_buffer, load_expert_buffer,
                                           load_init_actor, mixed_batch)
from recipes import utils
from recipes.collect_expert import ensure_expert_demos


def train(cfg: DictConfig) -> dict:
    """Run (or resume) one training run; returns the final counters and evaluation."""
    utils.validate_config(cfg)
    run_dir = Path(str(cfg.run_dir))
    ckpt_root = run_dir / "checkpoints"
    ckpt = ckpt_io.latest_checkpoint(ckpt_root)
    if ckpt is not None and not cfg.resume:
        raise utils.ConfigError(f"run_dir={str(run_dir)!r} already holds checkpoints: pass resume=true to "
                                "continue it, or choose another run_dir")
    algo = cfg.algo.name
    algorithm = get_algorithm(algo)  # the registry: agent, loss, optimisers and update step of this method
    utils.seed_everything(int(cfg.seed))
    if int(cfg.num_threads) > 0:
        torch.set_num_threads(int(cfg.num_threads))

    # ---- env (a probe env gives the specs; it is also the held-out evaluation env) -----------
    eval_env = utils.make_env(utils.env_config(cfg, int(cfg.seed) + int(cfg.eval.seed_offset)))

    # ---- agent, loss, optimisers, schedulers, buffers -----------------------------------------
    agent = algorithm.make_agent(cfg, eval_env)
    if algorithm.uses_expert and ckpt is None:  # algo.bc.init_actor: BC starts from that actor (a resume has its own)
        load_init_actor(cfg, agent.actor)
    loss_module, target_updater = algorithm.make_loss(cfg, agent, eval_env)
    optimizers = algorithm.make_optimizers(cfg, loss_module)
    schedulers = utils.make_scheduler(cfg, optimizers)
    update = algorithm.make_update(cfg, loss_module, optimizers, target_updater)
    replay_buffer = utils.make_replay_buffer(cfg)
    if algorithm.uses_expert:  # a fresh clone has no demos: collect algo.bc.collect_episodes of them, cached
        ensure_expert_demos(cfg)
    expert_buffer = load_expert_buffer(cfg) if algorithm.uses_expert else None
    bc_buffer = load_bc_buffer(cfg, expert_buffer) if algorithm.uses_expert else None  # + DAgger rounds, if any

    counters = {
        "frames": 0, "train_frames": 0, "updates": 0, "episodes": 0, "iterations": 0, "bc_pretrain_steps": 0, "critic_warmup_steps": 0,
        "last_eval_frames": 0, "last_ckpt_frames": 0, "process_start_frames": 0,
    }
    history = {"best_success": float("-inf"), "last_eval": {}}

    def state() -> dict:  # tensors and plain containers only: it loads with weights_only=True
        return {
            "counters": dict(counters),
            "history": dict(history),
            "loss_module": loss_module.state_dict(),
            "exploration_policy": agent.exploration_policy.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
            "schedulers": {k: s.state_dict() for k, s in schedulers.items()},
            "rng": ckpt_io.rng_state(),
            "config": OmegaConf.to_container(cfg, resolve=True),
        }

    # ---- resume ---------------------------------------------------------------------------------
    if cfg.resume and ckpt is None:
        print(f"resume=true but {ckpt_root} holds no checkpoint: starting a new run", flush=True)
    if cfg.resume and ckpt is not None:
        saved = ckpt_io.load_checkpoint(ckpt, replay_buffer)
        loss_module.load_state_dict(saved["loss_module"])
        agent.exploration_policy.load_state_dict(saved["exploration_policy"])
        for k, o in optimizers.items():
            o.load_state_dict(saved["optimizers"][k])
        for k, s in schedulers.items():
            s.load_state_dict(saved["schedulers"][k])
        counters.update(saved["counters"])
        history.update(saved["history"])
        ckpt_io.set_rng_state(saved["rng"])
        print(f"resumed from {ckpt}: frames={counters['frames']} updates={counters['updates']} "
              f"episodes={counters['episodes']} buffer={len(replay_buffer)}", flush=True)
    counters["process_start_frames"] = counters["frames"]
    # the code that trained the actor: the revision of every process of the run, with the frame it started at
    # (read now, not when a file is saved, so a commit made while the run trains is not named)
    revision = ckpt_io.git_revision()
    history["git_revisions"] = [*history.get("git_revisions", []),
                                {"from_frames": int(counters["frames"]), "git_revision": revision}]

    logger = utils.make_logger(cfg, run_dir)

    def log(values: dict, step: int) -> None:
        if logger is not None:
            for k, v in values.items():
                if np.isfinite(v):
                    logger.log_scalar(k, float(v), step=step)

    def checkpoint() -> None:
        counters["last_ckpt_frames"] = counters["frames"]
        ckpt_io.save_checkpoint(ckpt_root, state(), replay_buffer, keep=int(cfg.checkpoint.keep))

    def save_actor(path: Path, ev: dict) -> None:
        ckpt_io.save_actor(path, agent.actor.state_dict(), algo=algo, config=OmegaConf.to_container(cfg, resolve=True),
                           git_revision=revision, git_revisions=list(history["git_revisions"]),
                           counters=dict(counters), final_eval=ev)

    def keep_if_best(ev: dict) -> None:
        """eval.keep_best: the actor with the best held-out (success, return) so far, the starting actor
        included, goes to ``best_actor.pt`` (model selection on the training-time eval seeds, which are not the
        evaluation recipe's trials), so an online phase that unlearns what BC knew cannot lose it."""
        if not cfg.eval.get("keep_best", False) or not np.isfinite(ev.get("success", float("nan"))):
            return
        score = [float(ev["success"]), float(ev["return"])]
        if history.get("best_score") is None or score > history["best_score"]:
            history["best_score"], history["best_frames"] = score, counters["frames"]
            save_actor(run_dir / "best_actor.pt", ev)

    # ---- BC pre-training of the actor on the expert buffer (ae_td3) ------------------------------
    if expert_buffer is not None and counters["bc_pretrain_steps"] < int(cfg.algo.bc.pretrain_steps):
        bc_optim = torch.optim.Adam(params(loss_module.actor_network_params), lr=cfg.algo.bc.pretrain_lr)
        steps = range(counters["bc_pretrain_steps"], int(cfg.algo.bc.pretrain_steps))
        for step in tqdm.tqdm(steps, desc="BC pre-training", disable=not cfg.progress):
            bc_loss = loss_module.bc.bc_error(bc_buffer.sample(int(cfg.algo.bc.batch_size)))
            bc_optim.zero_grad(set_to_none=True)
            bc_loss.backward()
            bc_optim.step()
            counters["bc_pretrain_steps"] = step + 1
            if step % 100 == 0:
                log({"pretrain/bc_error": bc_loss.item()}, step)
        hard_sync_target_actor(loss_module)
        checkpoint()

    # ---- critic warm-up on the demos (a deviation from the paper; algo.critic_warmup_steps=0 skips it) -------
    warmup = int(cfg.algo.get("critic_warmup_steps", 0)) if algorithm.online else 0
    if expert_buffer is not None and counters["critic_warmup_steps"] < warmup:
        steps = range(counters["critic_warmup_steps"], warmup)
        for step in tqdm.tqdm(steps, desc="critic warm-up on the demonstrations", disable=not cfg.progress):
            q_loss, _ = loss_module.value_loss(expert_buffer.sample(int(cfg.optim.batch_size)))
            optimizers["critic"].zero_grad(set_to_none=True)
            q_loss.backward()
            optimizers["critic"].step()
            target_updater.step()
            counters["critic_warmup_steps"] = step + 1
            if step % 100 == 0:
                log({"pretrain/critic_loss": q_loss.item()}, step)
        checkpoint()
    demo_share = float(cfg.algo.get("demo_share", 0.0)) if expert_buffer is not None else 0.0
    if algorithm.online and cfg.eval.get("keep_best", False) and counters["frames"] == 0 \
            and history.get("best_score") is None and int(cfg.eval.episodes) > 0:
        start = utils.evaluate(cfg, eval_env, agent.eval_policy)  # the actor the online phase starts from
        log({f"eval/{k}": v for k, v in start.items()}, 0)
        save_actor(run_dir / "start_actor.pt", start)  # kept whatever wins later: a candidate for validation
        keep_if_best(start)
        checkpoint()

    # ---- online phase ---------------------------------------------------------------------------
    total_frames = int(cfg.train.total_frames) if algorithm.online else 0  # algo=bc: pre-training only
    total_episodes = int(cfg.train.total_episodes)
    remaining = total_frames - counters["frames"]
    recent = {k: deque(maxlen=20) for k in ("return", "success", "collision")}
    pbar = tqdm.tqdm(total=total_frames, initial=counters["frames"], desc=algo, disable=not cfg.progress)
    t0 = time.perf_counter()

    def finished() -> bool:
        return counters["frames"] >= total_frames or (0 < total_episodes <= counters["episodes"])

    if remaining > 0 and not finished():
        collector = utils.make_collector(
            cfg,
            agent.exploration_policy,
            seed=int(cfg.seed) + counters["frames"],  # a resumed run sees new episodes, reproducibly
            total_frames=remaining,
            init_random_frames=max(0, int(cfg.train.init_random_frames) - counters["frames"]),
        )
        for batch in _guarded(collector, checkpoint):
            batch = batch.reshape(-1)
            n = batch.numel()
            stats = utils.episode_stats(batch, cfg)
            replay_buffer.extend(batch)  # camera/*, gaussians/*, info/* are dropped on the way in
            counters["frames"] += n
            counters["iterations"] += 1
            succ = stats["success"] or [float("nan")] * len(stats["return"])
            for i, (ret, ok) in enumerate(zip(stats["return"], succ)):  # per episode: Figure 9's x axis
                log({"episode/return": ret, "episode/success": ok}, counters["episodes"] + i + 1)
            counters["episodes"] += len(stats["return"])
            if agent.exploration is not None:
                agent.exploration.step(n)
            for k in recent:
                recent[k].extend(stats[k])

            # gradient updates, once the random warm-up is over
            metrics: dict = {}
            if counters["frames"] >= int(cfg.train.init_random_frames) and len(replay_buffer) >= cfg.optim.batch_size:
                # floor(frames trained on x utd) updates in total, so a fractional ratio never drifts
                counters["train_frames"] += n
                due = int(counters["train_frames"] * float(cfg.train.utd_ratio)) - counters["updates"]
                for _ in range(due):
                    sample = mixed_batch(replay_buffer, expert_buffer, int(cfg.optim.batch_size), demo_share)
                    expert = bc_buffer.sample(int(cfg.algo.bc.batch_size)) if bc_buffer is not None else None
                    counters["updates"] += 1
                    metrics = update(sample, expert, counters["updates"])
                collector.update_policy_weights_()

            # logs and the progress bar
            fps = (counters["frames"] - counters["process_start_frames"]) / max(time.perf_counter() - t0, 1e-9)
            train_log = {f"train/{k}": v for k, v in metrics.items()}
            if "explore_switch" in batch.keys():  # executed primitive != greedy one (PrimitiveSwitch)
                train_log["train/explore_switch_frac"] = batch["explore_switch"].float().mean().item()
            train_log.update({f"train/episode_{k}": float(np.mean(v)) for k, v in stats.items() if v})
            train_log.update({"train/episodes": counters["episodes"], "train/updates": counters["updates"],
                              "train/fps": fps})
            log(train_log, counters["frames"])
            pbar.update(n)
            pbar.set_postfix(
                ret=f"{np.mean(recent['return']):.2f}" if recent["return"] else "-",
                succ=f"{np.mean(recent['success']):.2f}" if recent["success"] else "-",
                ep=counters["episodes"],
            )

            # periodic deterministic evaluation on held-out seeds; LR plateau on its success
            if counters["frames"] - counters["last_eval_frames"] >= int(cfg.eval.interval_frames) > 0:
                counters["last_eval_frames"] = counters["frames"]
                ev = utils.evaluate(cfg, eval_env, agent.eval_policy)
                history["last_eval"] = ev
                history["best_success"] = max(history["best_success"], ev["success"])
                keep_if_best(ev)
                if np.isfinite(ev["success"]):
                    for s in schedulers.values():
                        s.step(ev["success"])
                log({f"eval/{k}": v for k, v in ev.items()}, counters["frames"])
                log({f"lr/{k}": o.param_groups[0]["lr"] for k, o in optimizers.items()}, counters["frames"])

            if counters["frames"] - counters["last_ckpt_frames"] >= int(cfg.checkpoint.interval_frames):
                checkpoint()
            if finished():
                break
        collector.shutdown()
    pbar.close()

    # ---- final evaluation, checkpoint and the actor on its own -------------------------------
    # the periodic eval already ran at this very frame (interval divides the budget): the same actor on the
    # same reseeded episodes gives the same figures, so it is the final eval, not run twice
    evaluated_here = counters["frames"] > 0 and counters["last_eval_frames"] == counters["frames"]
    if evaluated_here and history["last_eval"]:
        final = dict(history["last_eval"])
    else:
        final = utils.evaluate(cfg, eval_env, agent.eval_policy) if int(cfg.eval.episodes) > 0 else {}
    history["last_eval"] = final
    log({f"eval/final_{k}": v for k, v in final.items()}, counters["frames"])
    keep_if_best(final)
    checkpoint()
    save_actor(run_dir / "actor.pt", final)
    eval_env.close()
    return {"counters": dict(counters), "final_eval": final}


class CollectionWorkerDied(RuntimeError):
    """A collection worker (a ParallelEnv or collector process, or a Ray actor) died mid-run."""


def _guarded(collector, checkpoint):
    """Iterate the collector; if a worker dies, save a checkpoint of what was learned and fail loudly, naming
    the worker (torchrl reports e.g. "worker 1 (exit code -9)"), instead of hanging or losing the run."""
    it = iter(collector)
    while True:
        try:
            batch = next(it)
        except StopIteration:
            return
        except (RuntimeError, EOFError, BrokenPipeError, ConnectionError) as err:
            checkpoint()
            try:
                collector.shutdown()
            except Exception:  # noqa: BLE001 - the collector is already broken; the original error matters
                pass
            raise CollectionWorkerDied(
                f"a collection worker died: {err}. A checkpoint was saved; rerun with resume=true to continue."
            ) from err
        yield batch


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> None:
    out = train(cfg)
    print(OmegaConf.to_yaml(OmegaConf.create(out)))


if __name__ == "__main__":
    main()
