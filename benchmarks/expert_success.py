"""Push-and-grasp expert per scenario: harvest success, entrapment, rigid contact, steps and sim time.

The scripted straight-in pilot runs on the same seeds in the same run as the baseline (``--no-baseline`` skips
it). Every episode is one seed: ``env.set_seed(seed)`` then a rollout of at most 600 steps.
Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/expert_success.py [--episodes 20] [--no-camera]``
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.envs.orchard.scenarios import SCENARIOS
from pushavoid_trl.modules.expert import PushAndGraspExpert
from pushavoid_trl.modules.pilot import ScriptedPilot


def run_episode(env, policy, seed: int, max_steps: int = 600) -> dict:
    env.set_seed(seed)
    td = env.reset()
    steps = ent = rig = 0
    t0 = time.perf_counter()
    with torch.no_grad():
        while True:
            td = env.step(policy(td))
            nxt = td["next"]
            steps += 1
            ent += int(nxt["info", "entrapment"])
            rig += int(nxt["info", "rigid_contact"])
            if bool(nxt["done"]) or steps >= max_steps:
                break
            td = nxt
    return {"harvested": bool(nxt["info", "harvested"]), "steps": steps, "entrapment": ent, "rigid": rig,
            "sim_time": float(nxt["info", "sim_time"]), "wall": time.perf_counter() - t0}


def summarise(rows: list[dict]) -> dict:
    h = np.array([r["harvested"] for r in rows])
    st = np.array([r["sim_time"] for r in rows])
    return {
        "harvest": f"{h.sum()}/{len(h)} ({100 * h.mean():.0f}%)",
        "entrap": np.mean([r["entrapment"] for r in rows]),
        "rigid": np.mean([r["rigid"] for r in rows]),
        "rigid_eps": sum(r["rigid"] > 0 for r in rows),
        "steps": np.mean([r["steps"] for r in rows]),
        "sim_time": st[h].mean() if h.any() else float("nan"),
        "wall": np.mean([r["wall"] for r in rows]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    ap.add_argument("--no-camera", action="store_true", help="skip rendering (the fruit counts as localized)")
    ap.add_argument("--no-baseline", action="store_true", help="do not run the scripted pilot")
    args = ap.parse_args()
    seeds = range(args.first_seed, args.first_seed + args.episodes)
    table = []
    for name in args.scenarios:
        env = make_orchard_env(name, seed=0, render_camera=not args.no_camera)
        policies = {"expert": PushAndGraspExpert(env)}
        if not args.no_baseline:
            policies["pilot"] = ScriptedPilot()
        for label, policy in policies.items():
            rows = [run_episode(env, policy, s) for s in seeds]
            table.append((name, label, summarise(rows)))
            print(name, label, table[-1][2], flush=True)
        env.close()
    print(f"\nseeds {seeds.start}..{seeds.stop - 1}, camera {'off' if args.no_camera else 'on'}; per episode means; "
          "sim time over harvested episodes\n")
    print("| scenario | policy | harvest | entrapment steps | rigid-contact steps | episodes with rigid contact "
          "| steps | sim time (s) | wall (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, label, s in table:
        print(f"| {name} | {label} | {s['harvest']} | {s['entrap']:.1f} | {s['rigid']:.1f} | {s['rigid_eps']} "
              f"| {s['steps']:.0f} | {s['sim_time']:.2f} | {s['wall']:.1f} |")


if __name__ == "__main__":
    main()
