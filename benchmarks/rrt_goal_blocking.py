"""Why the paper's RRT-Connect finds no path in our lab scenes: is any grasp pose collision-free in the map?

For the paired scenes of the evaluation (seed 0, trials 0..N-1, the 4 lab scenarios) this resets the pipeline,
takes the fruit estimate rrt_connect plans to, and counts the grasp-pose goal set's configurations that are
free under the planner's obstacle model, for the default (k = 2 sigma, 5 mm clearance) and looser models. It
also counts, per map class, the Gaussians that block the goals (the planner itself has no semantics).

    python benchmarks/rrt_goal_blocking.py --trials 20      # prints a markdown table
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from pushavoid_trl.evaluation.runner import paired_seed
from pushavoid_trl.evaluation.methods import load_policy, make_method_env
from pushavoid_trl.planners.rrt_connect import RRTConnectPlanner

MODELS = {"k=2, clearance 5 mm (default)": (2.0, 0.005), "k=1, clearance 0": (1.0, 0.0),
          "k=0.5, clearance 0": (0.5, 0.0)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--scenarios", default="single_flexible,multi_flexible,rigid,hybrid")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for scen in args.scenarios.split(","):
        free = {m: 0 for m in MODELS}
        flex_only = rigid_any = seen = 0
        for t in range(args.trials):
            env = make_method_env("rrt_connect", scen, paired_seed(0, scen, t))
            try:
                pol = load_policy("rrt_connect", env=env, checkpoint=None, seed=0)
                td = env.reset()
                fruit, target = pol._perceive(td)
                if fruit is None:
                    continue
                seen += 1
                q = td["arm", "joint_pos"].double().numpy()
                goals = pol._grasp_goals(fruit, float(q[3]))
                for name, (k, c) in MODELS.items():
                    p = RRTConnectPlanner(pol.planner.capsule_fn, pol.planner.lower, pol.planner.upper, k_sigma=k,
                                          obstacle_model="ellipsoid", clearance=c, fixed_wrist=True)
                    obs = p.obstacles(td["gaussians"], exclude=target)
                    free[name] += int((~p.collides(torch.as_tensor(goals), obs)).any())
                blk = pol._blockers(td, target, goals, pol.planner.obstacles(td["gaussians"], exclude=target))
                flex_only += int(blk[3] == 0 and blk[2] > 0)
                rigid_any += int(blk[3] > 0)
            finally:
                env.close()
        rows.append((scen, seen, free, flex_only, rigid_any))
    print("| scenario | fruit in map at reset | " + " | ".join(f"free grasp pose, {m}" for m in MODELS)
          + " | blocked by flexible only (default) | blocked by rigid (default) |")
    print("|---|---|" + "---|" * (len(MODELS) + 2))
    for scen, seen, free, fo, ra in rows:
        print(f"| {scen} | {seen}/{args.trials} | " + " | ".join(str(free[m]) for m in MODELS) + f" | {fo} | {ra} |")


if __name__ == "__main__":
    main()
