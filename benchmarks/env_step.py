"""Env steps per second, and one env step's wall time against raw ``mj_step`` of the same 25 substeps.

Both are measured in the same run on the same compiled model. The goal (issue: orchard world) is an env
overhead of at most 2x raw physics without camera rendering. Prints a per-stage profile of the rest.
Run: ``.venv/bin/python benchmarks/env_step.py [--steps 400]``
"""
from __future__ import annotations

import argparse
import cProfile
import pstats
import time

import mujoco
import numpy as np
import torch
from tensordict import TensorDict

from pushavoid_trl.envs import make_orchard_env

STAGES = {
    "physics (mj_step)": ("engine.py:", "step"),
    "differential IK (pytorch-kinematics)": ("kinematics.py:", "ik_step"),
    "camera render (depth+seg)": ("entities.py:", "cache_frame"),
    "entrapment (mj_geomDistance)": ("task.py:", "_check_entrapment"),
    "contacts scan (after_substep)": ("task.py:", "after_substep"),
    "composer observation updater": ("updater.py:", "update"),
    "torchrl wrapper (read_obs/specs)": ("torchrl_env.py:", "read_obs"),
}


def time_env(env, steps: int, seed: int = 0) -> float:
    g = torch.Generator().manual_seed(seed)
    td = env.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        td["action"] = torch.randint(0, 6, (), generator=g)
        td = env.step(td)["next"]
        if bool(td["done"]):
            td = env.reset()
    return (time.perf_counter() - t0) / steps


def time_raw(env, steps: int) -> float:
    model = env.physics.model.ptr
    data = mujoco.MjData(model)
    mujoco.mj_copyData(data, model, env.physics.data.ptr)
    n_sub = int(round(env.task.control_timestep / env.task.physics_timestep))
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data, nstep=n_sub)
    return (time.perf_counter() - t0) / steps


def profile(env, steps: int) -> None:
    pr = cProfile.Profile()
    pr.enable()
    total = time.perf_counter()
    time_env(env, steps, seed=1)
    total = time.perf_counter() - total
    pr.disable()
    stats = pstats.Stats(pr).stats
    print(f"  per-stage (cumulative, ms per env step; total {1e3 * total / steps:.2f} ms under the profiler):")
    for label, (file, fn) in STAGES.items():
        cum = sum(v[3] for k, v in stats.items() if k[0].endswith(file[:-1]) and k[2] == fn)
        print(f"    {label:40s} {1e3 * cum / steps:7.3f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--scenario", default="hybrid")
    args = ap.parse_args()
    torch.set_num_threads(1)
    for render in (False, True):
        env = make_orchard_env(args.scenario, seed=0, render_camera=render)
        time_env(env, 20)  # warm-up
        t_env = time_env(env, args.steps)
        t_raw = time_raw(env, args.steps)
        tag = "with camera (64x40 depth+seg)" if render else "without camera rendering"
        print(f"[{tag}] env step {1e3 * t_env:.3f} ms ({1 / t_env:.0f} steps/s); raw mj_step x25 "
              f"{1e3 * t_raw:.3f} ms ({1 / t_raw:.0f}/s, {25 / t_raw:.0f} substeps/s); "
              f"overhead ratio env/raw = {t_env / t_raw:.2f}x")
        profile(env, args.steps // 2)
        env.close()


if __name__ == "__main__":
    main()
