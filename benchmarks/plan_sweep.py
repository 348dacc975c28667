"""Rehearse a grid of expert plan overrides on the bare env, for scenes where every shipped plan traps: which plans
would do better, as candidates for new ``LOOKAHEAD_VARIANTS`` / ``NEAR_FRUIT_VARIANTS``.

Each scene is one seed of the scenario, rehearsed from its first step on the camera-less copy
(``PushAndGraspExpert.rehearse``, exact on the bare env). The grid crosses the near-fruit lift (``lift_back``), the
push direction (``push_angle_deg``) and one other override. Prints, per seed, the best plans in the lookahead's own
order: a grasp, no rigid contact, the fewest severe and trapped steps, the fewest steps.

Run: ``.venv/bin/python benchmarks/plan_sweep.py --scenario hybrid --seeds 0 1 10 [--top 6]`` (~6.5 min a seed on a
2-core AMD EPYC: 315 rehearsals).
"""
from __future__ import annotations

import argparse
import time

import torch

from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.modules.expert import PushAndGraspExpert

LIFT_BACKS = (None, 0.045, 0.055, 0.065, 0.085)
PUSH_ANGLES = (None, 0.0, 90.0, 180.0, 270.0, 330.0, 210.0)
EXTRAS = ({}, {"push_detours": True}, {"finger_push_pass": 0.06}, {"finger_push_pass": 0.10},
          {"sweep_overshoot": 0.02}, {"sweep_overshoot": 0.06}, {"grasp_laterals": (0.0, -0.01, 0.01, -0.02, 0.02)},
          {"guide_margin": 0.025}, {"pregrasp_scale": 0.5})


def grid() -> list[dict]:
    """Every combination of a lift, a push angle (None: the expert's default for each) and one extra override."""
    out = []
    for lift in LIFT_BACKS:
        for angle in PUSH_ANGLES:
            for extra in EXTRAS:
                v = dict(extra)
                if lift is not None:
                    v["lift_back"] = lift
                if angle is not None:
                    v["push_angle_deg"] = angle
                out.append(v)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="hybrid")
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--top", type=int, default=6)
    args = ap.parse_args()
    torch.set_num_threads(1)
    plans = grid()
    for seed in args.seeds:
        env = make_orchard_env(args.scenario, seed=seed, render_camera=False)
        env.set_seed(seed)
        env.reset()
        expert = PushAndGraspExpert(env)
        t0 = time.perf_counter()
        outcomes = [(expert.rehearse(v), v) for v in plans]
        outcomes.sort(key=lambda o: PushAndGraspExpert._rehearsal_cost(o[0]))
        print(f"{args.scenario} seed {seed}: {len(plans)} plans in {time.perf_counter() - t0:.0f} s; best "
              f"(grasped, rigid, severe, trapped, steps):", flush=True)
        for r, v in outcomes[: args.top]:
            print(f"  {r['grasped']!s:5} {r['rigid']:3d} {r['severe']:3d} {r['entrapment']:3d} {r['steps']:4d}  {v}",
                  flush=True)
        env.close()


if __name__ == "__main__":
    main()
