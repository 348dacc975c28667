"""How much room the scenes leave the robot beside their rigid branches: the best approach's capsule clearance.

For every seed, the push-and-grasp expert plans on the bare env (ground-truth geometry) with an unreachable
``rigid_margin``, so that it returns the candidate approach (push path or detour, retreat included) with the
*largest* clearance of the robot's bounding capsules (``ArmKinematics.capsules``, the shield's own model) to the
trunk, the rigid branches and the neighbouring trunks. A scene whose best clearance lies below the shield's own
allowance (capsule pad + cache margin + the perceived Gaussians' k-sigma extent) cannot be harvested by any
shielded policy that stays on the arm's only approach direction (the RPPR wrist always points radially).
Prints the quantiles and the share of seeds at or above each threshold, per scenario.

Run: ``.venv/bin/python benchmarks/rigid_clearance.py [--seeds 40] [--scenarios rigid hybrid]``
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.modules.expert import ExpertConfig, PushAndGraspExpert
from pushavoid_trl.transforms.orchard_shield import ORCHARD_CACHE_MARGIN, ORCHARD_CAPSULE_PAD

THRESHOLDS = (0.0, 0.01, 0.02, 0.03)


def best_clearances(scenario: str, seeds: range) -> np.ndarray:
    """Largest capsule clearance (m) over the expert's candidate approaches, one per seed."""
    env = make_orchard_env(scenario, seed=seeds.start, render_camera=False)
    expert = PushAndGraspExpert(env, config=ExpertConfig(rigid_margin=float("inf")))  # none feasible: the max
    out = []
    for s in seeds:
        env.set_seed(s)
        expert(env.reset())  # its first action plans the episode's approach from the observation pose
        out.append(expert.plan_info["clearance"])
    env.close()
    return np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=40)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--scenarios", nargs="+", default=["rigid", "hybrid"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    from env_step import cpu_name

    seeds = range(args.first_seed, args.first_seed + args.seeds)
    print(f"best capsule clearance to rigid geometry over the expert's candidate approaches, seeds "
          f"{seeds.start}..{seeds.stop - 1}, bare env ({cpu_name()}); the shield adds "
          f"{ORCHARD_CAPSULE_PAD * 1000:.0f} mm pad + {ORCHARD_CACHE_MARGIN * 1000:.0f} mm cache margin "
          f"+ the Gaussians' k-sigma extent\n")
    print("| scenario | min | p10 | p25 | median | p75 | p90 | " + " | ".join(f">= {t * 100:.0f} cm" for t in THRESHOLDS)
          + " |")
    print("|---|---|---|---|---|---|---|" + "---|" * len(THRESHOLDS))
    for name in args.scenarios:
        c = best_clearances(name, seeds)
        q = np.quantile(c, [0, 0.1, 0.25, 0.5, 0.75, 0.9]) * 100
        share = [f"{(c >= t).mean() * 100:.0f}%" for t in THRESHOLDS]
        print(f"| {name} | " + " | ".join(f"{v:.1f}" for v in q) + " | " + " | ".join(share) + " |")
    print("\n(clearances in cm)")


if __name__ == "__main__":
    main()
