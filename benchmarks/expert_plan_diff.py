"""How many scenes get a different first plan from the expert's current defaults than from another ExpertConfig.

Session 7 widened the detours' grasp heights to +-3 cm and the rigid margin to 1.5 cm; the 600 `random` demos had
been collected with +-2 cm and 1 cm. This plans each seed's first approach (bare env, camera off) with both and
prints the seeds whose plans differ, then the count.

Run: ``.venv/bin/python benchmarks/expert_plan_diff.py [--scenario random] [--seeds 600]
[--old '{"grasp_heights": [0, -0.01, 0.01, -0.02, 0.02], "rigid_margin": 0.01}']``
"""
from __future__ import annotations

import argparse
import json

import torch

from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.modules.expert import ExpertConfig, PushAndGraspExpert


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="random")
    ap.add_argument("--seeds", type=int, default=600)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--old", default='{"grasp_heights": [0, -0.01, 0.01, -0.02, 0.02], "rigid_margin": 0.01}',
                    help="JSON dict of the ExpertConfig fields to compare the defaults with")
    args = ap.parse_args()
    torch.set_num_threads(1)
    old_cfg = ExpertConfig.from_mapping(json.loads(args.old))
    env = make_orchard_env(args.scenario, seed=0, render_camera=False)
    old, new = PushAndGraspExpert(env, config=old_cfg), PushAndGraspExpert(env)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    differ = 0
    for s in seeds:
        env.set_seed(s)
        td = env.reset()
        old(td.clone())
        new(td)
        if old.plan_info["candidate"] != new.plan_info["candidate"]:
            differ += 1
            print(f"seed {s}: {old.plan_info['candidate']} ({old.plan_info['clearance'] * 100:.1f} cm) -> "
                  f"{new.plan_info['candidate']} ({new.plan_info['clearance'] * 100:.1f} cm)", flush=True)
    env.close()
    print(f"{args.scenario} seeds {seeds.start}..{seeds.stop - 1}: {differ} of {len(seeds)} first plans differ")


if __name__ == "__main__":
    main()
