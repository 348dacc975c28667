"""The control step's observation read directly (``FastSubstepEnvironment._read_plain_observation``) against
composer's observation updater, as ratios to raw physics measured in interleaved rounds of one run.

Base env without camera, ``--num-envs`` envs batched (issue 11's "base env at most 2x raw physics"). Both sides
step the same envs from the same states, so the difference is only the read; the trajectories are the same
(``tests/test_fast_substep.py``, ``benchmarks/trajectory_hash.py``).

Run: ``.venv/bin/python benchmarks/observation_read.py [--num-envs 8] [--steps 30] [--rounds 6]``
"""
from __future__ import annotations

import argparse
import statistics

import torch

from env_step import RawPhysics, Stepper, cpu_name  # benchmarks/ is the script's folder, so on sys.path
from pushavoid_trl.envs.orchard.environment import FastSubstepEnvironment
from pushavoid_trl.envs.torchrl_env import make_batched_orchard_env


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=30, help="steps per env per round and side")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--scenario", default="random")
    args = ap.parse_args()
    torch.set_num_threads(1)
    env = make_batched_orchard_env(args.num_envs, args.scenario, seed=0, render_camera=False)
    stepper, raw = Stepper(env), RawPhysics(env.envs)
    direct = FastSubstepEnvironment._observables_are_plain
    times: dict[str, list[float]] = {"direct read": [], "composer's updater": [], "raw": []}
    try:
        for _ in range(args.rounds):
            for side, plain in (("direct read", direct), ("composer's updater", lambda self: False)):
                FastSubstepEnvironment._observables_are_plain = plain
                times[side].append(stepper(args.steps))
            times["raw"].append(raw(2 * args.steps))
    finally:
        FastSubstepEnvironment._observables_are_plain = direct
    print(f"CPU: {cpu_name()}; torch threads 1; scenario {args.scenario}; base env without camera, "
          f"{args.num_envs} envs batched; {args.rounds} interleaved rounds")
    print("| | ms per env-step (median) | ratio to raw mj_step x 25, per round (median) |")
    print("|---|---|---|")
    for side in ("raw", "direct read", "composer's updater"):
        ratios = [t / r for t, r in zip(times[side], times["raw"])]
        print(f"| {side} | {1e3 * statistics.median(times[side]):.3f} | {statistics.median(ratios):.2f}x "
              f"({', '.join(f'{x:.2f}' for x in ratios)}) |")
    gain = [o / n for o, n in zip(times["composer's updater"], times["direct read"])]
    print(f"composer's updater / direct read, per round: {', '.join(f'{x:.3f}' for x in gain)} "
          f"(median {statistics.median(gain):.3f})")


if __name__ == "__main__":
    main()
