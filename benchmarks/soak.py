"""Soak: 50,000 env steps of the full pipeline under a random-preference policy.

Prints resident memory every 5,000 steps; exits non-zero if memory grows by more than 10% after warm-up
(the first report) or if any observation is non-finite. Run:
``MUJOCO_GL=egl .venv/bin/python benchmarks/soak.py [--steps 50000]``
"""
from __future__ import annotations

import argparse
import resource
import sys
import time

import torch

import pushavoid_trl
from pushavoid_trl.modules.random_policy import RandomPolicy


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=50_000)
    ap.add_argument("--every", type=int, default=5_000)
    ap.add_argument("--scenario", default="random")
    args = ap.parse_args()
    torch.set_num_threads(1)
    env = pushavoid_trl.make_env(args.scenario, seed=0)
    spec = env.full_action_spec[env.action_key]
    policy = RandomPolicy("preference" if spec.dtype.is_floating_point else "index", seed=0)
    td = env.reset()
    warm = None
    t0 = time.perf_counter()
    episodes = 0
    with torch.no_grad():
        for i in range(1, args.steps + 1):
            td = env.step(policy(td))["next"]
            obs = td["observation"]
            if not torch.isfinite(obs).all():
                print(f"step {i}: non-finite observation at {torch.nonzero(~torch.isfinite(obs)).flatten().tolist()[:10]}")
                return 1
            if bool(td["done"]):
                td = env.reset()
                episodes += 1
            if i % args.every == 0:
                mem = rss_mb()
                warm = warm or mem
                growth = mem / warm - 1
                print(f"step {i:6d}  rss {mem:8.1f} MB  growth since warm-up {100 * growth:+.1f}%  "
                      f"episodes {episodes}  {i / (time.perf_counter() - t0):.0f} steps/s", flush=True)
                if growth > 0.10:
                    print("FAIL: resident memory grew by more than 10% after warm-up")
                    return 1
    print("soak passed: memory within 10% of warm-up, every observation finite")
    return 0


if __name__ == "__main__":
    sys.exit(main())
