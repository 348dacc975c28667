"""Collected frames per second of the full pipeline (env, perception, map, render, shield, policy).

Measured in one run, each printed with its ratio against the first line (issue 11 target in brackets). Every
collector steps the env a recipe's collector steps (:func:`collector_env`: no camera frames, no map in the output):

- 1 worker, ``--num-envs`` envs batched in its process (``Collector`` over ``make_env(num_envs=N)``);
- 2 workers x N envs (``MultiSyncCollector``, each worker process one batched env) [>= 1.8x], and the same with
  ``MultiAsyncCollector`` (each worker's batch handed over as it comes);
- 1 worker, 1 env (for reference), and optionally ``RayCollector`` with 2 local actors x N envs (``--ray``).

The CPU name and core count are printed: 2 workers can only reach 2x on a machine with 2 free cores.
``--ceiling`` also prints what this machine allows two processes at all: raw ``mj_step`` of the orchard model in
two processes at once against one alone (no torch, no pipe, no collector), the bound the 2-worker ratio is read
against.
Run: ``.venv/bin/python benchmarks/collect.py [--frames 800] [--num-envs 8] [--rounds 3] [--ceiling]``
"""
from __future__ import annotations

import argparse
import cProfile
import functools
import os
import pstats
import statistics
import time

import torch
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.envs import TransformedEnv

import pushavoid_trl
from pushavoid_trl.modules.random_policy import RandomPolicy
from pushavoid_trl.pipeline import ROLLOUT_EXCLUDED_KEYS
from pushavoid_trl.transforms import ExcludeSubtrees


def collector_env(scenario: str, seed: int, num_envs: int = 1):
    """The env a recipe's collector steps (``recipes/utils.py::make_env(rollout=True)``): the full pipeline without
    the camera frames and the map in its output, which its transforms keep themselves (2.8 MB a frame otherwise)."""
    env = pushavoid_trl.make_env(scenario, seed=seed, num_envs=num_envs)
    return TransformedEnv(env, ExcludeSubtrees(*ROLLOUT_EXCLUDED_KEYS))


def _policy_for(env) -> RandomPolicy:
    spec = env.full_action_spec[env.action_key]
    return RandomPolicy("preference" if spec.shape[-1:] == (8,) and spec.dtype.is_floating_point else "index")


def fps_of(collector, frames_per_batch: int) -> float:
    it = iter(collector)
    next(it)  # warm-up batch (process start, first reset) is not timed
    n, t0 = 0, time.perf_counter()
    for batch in it:
        n += batch.numel()
    dt = time.perf_counter() - t0
    collector.shutdown()
    return n / dt


def profile_stages(scenario: str, steps: int) -> None:
    env = pushavoid_trl.make_env(scenario, seed=0)
    policy = _policy_for(env)
    pr = cProfile.Profile()
    td = env.reset()
    t0 = time.perf_counter()
    pr.enable()
    for _ in range(steps):
        td = env.step(policy(td))["next"]
        if bool(td["done"]):
            td = env.reset()
    pr.disable()
    total = (time.perf_counter() - t0) / steps
    stats = pstats.Stats(pr).stats

    def cum(file_suffix: str, fn: str) -> float:
        return sum(v[3] for k, v in stats.items() if k[0].endswith(file_suffix) and k[2] == fn) / steps

    stages = {
        "physics (dm_control substeps)": cum("engine.py", "step"),
        "IK (pytorch-kinematics)": cum("kinematics.py", "ik_step") - 0.0,
        "camera render": cum("entities.py", "cache_frame"),
        "segmenter": cum("perception.py", "_call") if False else 0.0,
    }
    names = {}
    for k, v in stats.items():
        if k[2] in ("_call", "_step", "_inv_call", "_reset") and "transforms" in k[0] and not k[0].endswith("_base.py"):
            names.setdefault(os.path.basename(k[0]) + ":" + k[2], 0.0)
            names[os.path.basename(k[0]) + ":" + k[2]] += v[3] / steps
    print(f"  per-stage profile, ms per env step (total {1e3 * total:.2f} ms under the profiler):")
    for k, v in stages.items():
        if v:
            print(f"    {k:40s} {1e3 * v:7.2f}")
    for k, v in sorted(names.items(), key=lambda kv: -kv[1])[:8]:
        print(f"    transform {k:30s} {1e3 * v:7.2f}")
    env.close()


def _raw_physics_rate(scenario: str, seconds: float, start, out) -> None:
    """One process: control steps a second of ``env_step.RawPhysics`` (mj_step x 25 of the orchard model) for
    ``seconds`` after ``start``."""
    from env_step import RawPhysics  # benchmarks/ is on sys.path (spawned workers inherit it)

    from pushavoid_trl.envs import make_orchard_env

    env = make_orchard_env(scenario, seed=0, render_camera=False)
    env.reset()
    raw = RawPhysics([env])
    start.wait()
    n, busy, t0 = 0, 0.0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        busy += raw(50) * 50
        n += 50
    out.put(n / busy)
    env.close()


def two_process_ceiling(scenario: str, seconds: float = 10.0) -> tuple[float, float]:
    """(rate of one process alone, summed rate of two at once), control steps a second of raw physics."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    rates = []
    for n_proc in (1, 2):
        start, out = ctx.Barrier(n_proc), ctx.Queue()
        procs = [ctx.Process(target=_raw_physics_rate, args=(scenario, seconds, start, out)) for _ in range(n_proc)]
        for p in procs:
            p.start()
        rates.append(sum(out.get() for _ in procs))
        for p in procs:
            p.join()
    return rates[0], rates[1]


def main() -> None:
    from env_step import cpu_name  # benchmarks/ is on sys.path when run as a script

    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=800, help="timed frames per configuration")
    ap.add_argument("--num-envs", type=int, default=8, help="envs batched in each worker")
    ap.add_argument("--scenario", default="random")
    ap.add_argument("--ray", action="store_true", help="also time RayCollector (2 local actors)")
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--rounds", type=int, default=1, help="rounds of the 1- and 2-worker collectors, interleaved")
    ap.add_argument("--ceiling", action="store_true", help="also time raw physics in 2 processes against 1")
    args = ap.parse_args()
    torch.set_num_threads(1)
    n = args.num_envs
    fpb = 10 * n  # ten batched steps per batch
    total = args.frames + fpb
    make = functools.partial(collector_env, args.scenario, seed=0, num_envs=n)
    make2 = functools.partial(collector_env, args.scenario, seed=n, num_envs=n)
    probe = pushavoid_trl.make_env(args.scenario, seed=0)
    policy = _policy_for(probe)
    probe.close()
    factory = functools.partial(RandomPolicy, policy.mode, seed=0)
    one = f"1 worker x {n} envs (Collector, batched env)"
    configs = {
        one: lambda: fps_of(Collector(make, policy, frames_per_batch=fpb, total_frames=total), fpb),
        # a parameter-free policy has no weights to share: build it in each worker instead
        f"2 workers x {n} envs (MultiSyncCollector)": lambda: fps_of(
            MultiSyncCollector([make, make2], policy_factory=factory, frames_per_batch=2 * fpb,
                               total_frames=total), 2 * fpb),
        # the asynchronous one hands over each worker's batch as it comes: no worker waits for the slower one
        f"2 workers x {n} envs (MultiAsyncCollector)": lambda: fps_of(
            MultiAsyncCollector([make, make2], policy_factory=factory, frames_per_batch=fpb, total_frames=total), fpb),
    }
    # rounds interleave the configurations, and each ratio is taken within its round: the machine's speed drifts
    # by tens of percent over minutes, which a ratio of runs minutes apart would read as scaling
    per_round = [{k: run() for k, run in configs.items()} for _ in range(args.rounds)]
    for r, res in enumerate(per_round):
        print(f"round {r + 1}: " + ", ".join(f"{k} {v:.1f} fps (x{v / res[one]:.2f})" for k, v in res.items()))
    results = {k: statistics.median(res[k] for res in per_round) for k in configs}
    ratios = {k: statistics.median(res[k] / res[one] for res in per_round) for k in configs}
    results["1 worker x 1 env (Collector)"] = fps_of(
        Collector(functools.partial(collector_env, args.scenario, seed=0), policy,
                  frames_per_batch=fpb // n * 4, total_frames=args.frames // 4 + fpb // n * 4), fpb // n * 4)
    if args.ray:
        try:
            import ray
            from torchrl.collectors.distributed import RayCollector

            repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
            rc = RayCollector([make, make2], policy, frames_per_batch=fpb, total_frames=total, num_collectors=2,
                              ray_init_config={"num_cpus": 2, "include_dashboard": False, "ignore_reinit_error": True,
                                               "runtime_env": {"env_vars": {**{k: os.environ[k] for k in ("MUJOCO_GL",) if k in os.environ},
                                                                            "PYTHONPATH": repo}}},
                              remote_configs={"num_cpus": 1})
            results[f"2 actors x {n} envs (RayCollector, local Ray)"] = fps_of(rc, fpb)
            ray.shutdown()
        except ImportError:
            print("ray not installed: skipping RayCollector (pip install -e .[distributed])")
    first = results[one]
    print(f"collected frames/s, scenario={args.scenario}, CPU: {cpu_name()}, {os.cpu_count()} cores, "
          f"torch threads 1; median of {args.rounds} round(s), ratios taken within each round:")
    for k, v in results.items():
        print(f"  {k:50s} {v:7.1f} fps   x{ratios.get(k, v / first):.2f} vs 1 worker x {n} envs")
    if args.ceiling:
        alone, together = two_process_ceiling(args.scenario)
        print(f"  machine ceiling: raw mj_step x 25, 1 process {alone:7.1f} steps/s, 2 processes at once "
              f"{together:7.1f} steps/s in all = x{together / alone:.2f}")
    if not args.no_profile:
        profile_stages(args.scenario, 100)


if __name__ == "__main__":
    main()
