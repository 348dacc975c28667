"""Collected frames per second of the full pipeline (env, perception, map, render, shield, policy).

Measured in one run: 1 worker (``Collector``), 2 workers (``MultiSyncCollector`` over 2 env processes, and
``Collector`` over a 2-worker ``ParallelEnv`` with perception batched in the parent), and ``RayCollector``
with 2 local workers, each printed with its ratio against 1 worker. Then a per-stage profile of one env step.
Run: ``.venv/bin/python benchmarks/collect.py [--frames 400]``
"""
from __future__ import annotations

import argparse
import cProfile
import functools
import os
import pstats
import time

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import ParallelEnv, TransformedEnv

import pushavoid_trl
from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.modules.random_policy import RandomPolicy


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


def parent_batched_env(scenario: str, n: int):
    """Physics in n worker processes, perception + shield batched over the n envs in the parent."""
    full = pushavoid_trl.make_env(scenario, seed=0)
    raw = ParallelEnv(n, [functools.partial(make_orchard_env, scenario, seed=s) for s in range(n)])
    env = TransformedEnv(raw)
    for t in full.transform:
        env.append_transform(t.clone())
    full.close()
    return env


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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=400, help="timed frames per configuration")
    ap.add_argument("--fpb", type=int, default=40, help="frames per batch")
    ap.add_argument("--scenario", default="random")
    ap.add_argument("--skip-ray", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    total = args.frames + args.fpb
    make = functools.partial(pushavoid_trl.make_env, args.scenario, seed=0)
    probe = make()
    policy = _policy_for(probe)
    probe.close()
    results = {}
    results["1 worker (Collector)"] = fps_of(Collector(make, policy, frames_per_batch=args.fpb, total_frames=total), args.fpb)
    results["2 workers (MultiSyncCollector, per-worker perception)"] = fps_of(
        MultiSyncCollector([make, functools.partial(pushavoid_trl.make_env, args.scenario, seed=1)],
                           # a parameter-free policy has no weights to share: build it in each worker instead
                           policy_factory=functools.partial(RandomPolicy, policy.mode, seed=0),
                           frames_per_batch=args.fpb, total_frames=total), args.fpb)
    results["2 workers (ParallelEnv, perception batched in parent)"] = fps_of(
        Collector(parent_batched_env(args.scenario, 2), policy, frames_per_batch=args.fpb, total_frames=total), args.fpb)
    if not args.skip_ray:
        try:
            import ray
            from torchrl.collectors.distributed import RayCollector

            repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
            rc = RayCollector([make, functools.partial(pushavoid_trl.make_env, args.scenario, seed=1)], policy,
                              frames_per_batch=args.fpb, total_frames=total, num_collectors=2,
                              ray_init_config={"num_cpus": 2, "include_dashboard": False, "ignore_reinit_error": True,
                                               "runtime_env": {"env_vars": {**{k: os.environ[k] for k in ("MUJOCO_GL",) if k in os.environ},
                                                                            "PYTHONPATH": repo}}},
                              remote_configs={"num_cpus": 1})
            it = iter(rc)
            next(it)
            n, t0 = 0, time.perf_counter()
            for b in it:
                n += b.numel()
            results["2 workers (RayCollector, local Ray)"] = n / (time.perf_counter() - t0)
            rc.shutdown()
            ray.shutdown()
        except ImportError:
            print("ray not installed: skipping RayCollector (pip install -e .[distributed])")
    base = results["1 worker (Collector)"]
    print(f"collected frames/s, scenario={args.scenario}, {os.cpu_count()} cores:")
    for k, v in results.items():
        print(f"  {k:55s} {v:7.1f} fps   x{v / base:.2f} vs 1 worker")
    profile_stages(args.scenario, 100)


if __name__ == "__main__":
    main()
