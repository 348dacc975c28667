"""The evaluator's learned-method episodes: one env per episode (``orchard_episode``) against one batched env
(``orchard_episodes``, what ``run_evaluation`` does with ``envs_per_worker``), timed in one run, same specs.

Both sides run the same ``--episodes`` paired trials of one learned method and scenario (the committed
checkpoint, ``make_specs`` seeds, ``--max-steps`` cap), env construction and policy loading included (the
evaluator pays both per episode, or per batch). It checks the records are identical and prints seconds,
env-steps per second and the ratio.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/evaluate_batched.py --episodes 8 --max-steps 100``
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from pushavoid_trl.evaluation.runner import EpisodeSpec, orchard_episode, orchard_episodes, paired_seed

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--num-envs", type=int, default=None, help="batch size (default: --episodes)")
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--method", default="td3")
    p.add_argument("--scenario", default="hybrid")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    torch.set_num_threads(1)
    from env_step import cpu_name  # benchmarks/ is the script's folder, so on sys.path

    ckpt = str(ROOT / "assets" / "checkpoints" / f"{a.method}.pt")
    specs = [EpisodeSpec(a.method, a.scenario, i, paired_seed(a.seed, a.scenario, i), a.max_steps, ckpt, False)
             for i in range(a.episodes)]
    n = a.num_envs or a.episodes
    t0 = time.perf_counter()
    single = [orchard_episode(s) for s in specs]
    t_single = time.perf_counter() - t0
    t0 = time.perf_counter()
    batched = orchard_episodes(specs, n)
    t_batched = time.perf_counter() - t0
    same = [o.record for o in single] == [o.record for o in batched]
    steps = sum(o.record.steps for o in single)
    print(f"CPU: {cpu_name()}, torch threads: {torch.get_num_threads()}")
    print(f"{a.episodes} {a.method} episodes, {a.scenario}, max {a.max_steps} steps ({steps} env-steps in all)")
    print(f"one env per episode : {t_single:7.1f} s  {steps / t_single:6.1f} env-steps/s")
    print(f"batched, {n} envs    : {t_batched:7.1f} s  {steps / t_batched:6.1f} env-steps/s")
    print(f"ratio (per-episode / batched): {t_single / t_batched:.2f}x; records identical: {same}")
    if not same:
        raise SystemExit("the batched records differ from the per-episode ones")


if __name__ == "__main__":
    main()
