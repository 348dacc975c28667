"""How fast can a harvest be on this arm? The fewest control steps of each evaluation trial, against the time target.

The arm moves by 1 cm Cartesian primitives along the world axes (``kinematics.STEP``), one per 0.05 s control step, so
a path costs its L1 length in steps. For each trial's scene (``paired_seed``, the evaluator's scenes) the floor is:

- reach: L1 distance from the TCP at reset to the fruit's graspable region (a ball of the fruit's radius about its
  centre: L1 to the centre less ``radius * sqrt(3)``), in steps, rounded up;
- grasp and detach: 1 close step and ``ceil(stem_break_distance / STEP)`` pulling steps, at the least;
- carry: L1 distance from the fruit to the bin's release box (inside its footprint, under 0.8 m), in steps;
- release: 1 step.

It ignores obstacles (every branch in the way costs a detour), the fingers' closing time and the observation phase,
so no policy can be faster on any trial. The expert's own times (records of ``recipes/evaluate.py``, e.g.
``docs/figures/ladder_fresh_s36/``) are compared trial by trial when ``--records`` gives them.

Run: ``.venv/bin/python benchmarks/time_floor.py --seed 0 --trials 20 [--records a.csv b.csv ...]``
"""
from __future__ import annotations

import argparse
import csv
import math
import statistics

import numpy as np

from pushavoid_trl.envs.orchard.task import BIN_POS, RELEASE_TOP
from pushavoid_trl.envs.torchrl_env import make_orchard_env
from pushavoid_trl.evaluation.runner import paired_seed
from pushavoid_trl.kinematics import STEP

LAB = ("single_flexible", "multi_flexible", "rigid", "hybrid")


def box_l1(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """L1 distance from ``p`` to the axis-aligned box [lo, hi]."""
    return float(np.sum(np.maximum(0.0, np.maximum(lo - p, p - hi))))


def floor_steps(env, seed: int) -> dict:
    """The step floor of one scene (module docstring): the scene the evaluator plays for ``seed``. ``seed_scene``
    then one reset draws it, as an env built with the seed does; ``set_seed`` resets at once, so a reset after it
    would draw the next scene."""
    env.seed_scene(seed)
    env.reset()
    task, physics = env.task, env.physics
    tcp = physics.data.site_xpos[task.arm.tcp_site_id].copy()
    fruit = physics.data.xpos[task._fruit_body_id].copy()
    radius = task.scene.fruit_radius if task.grasp_radius is None else task.grasp_radius
    reach = max(0, math.ceil((float(np.abs(fruit - tcp).sum()) - radius * math.sqrt(3.0)) / STEP - 1e-9))
    half = task.bin.half
    lo = np.array([BIN_POS[0] - half[0], BIN_POS[1] - half[1], BIN_POS[2]])
    hi = np.array([BIN_POS[0] + half[0], BIN_POS[1] + half[1], BIN_POS[2] + RELEASE_TOP])
    carry = math.ceil(box_l1(fruit, lo, hi) / STEP - 1e-9)
    detach = 1 + math.ceil(task.stem_break_distance / STEP - 1e-9)
    steps = reach + detach + carry + 1
    return {"reach": reach, "detach": detach, "carry": carry, "steps": steps,
            "time_s": steps * task.control_timestep}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0, help="the evaluator's seed (recipes/evaluate.py seed=)")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--records", nargs="*", default=[], help="records.csv files: the expert's times per trial")
    p.add_argument("--method", default="expert", help="the method whose records to compare")
    args = p.parse_args()
    recorded = {}
    for path in args.records:
        with open(path, newline="") as f:
            for r in csv.DictReader(f):
                if r["method"] == args.method and r["harvested"] == "True":
                    recorded[int(r["seed"])] = float(r["time_s"])
    print(f"| scenario | trials | floor: reach + detach + carry + release (steps, mean) | floor time (s), mean "
          f"[min, max] | {args.method} time over the same harvests (s) |")
    print("|---|---|---|---|---|")
    floors_all, mine_all = [], []
    for s in LAB:
        env = make_orchard_env(s, seed=0, render_camera=False)
        rows = [(paired_seed(args.seed, s, i), floor_steps(env, paired_seed(args.seed, s, i)))
                for i in range(args.trials)]
        env.close()
        t = [r["time_s"] for _, r in rows]
        floors_all += t
        parts = " + ".join(f"{statistics.mean(r[k] for _, r in rows):.0f}" for k in ("reach", "detach", "carry"))
        theirs = [(recorded[sd], r["time_s"]) for sd, r in rows if sd in recorded]
        mine_all += theirs
        cmp = (f"{statistics.mean(a for a, _ in theirs):.2f} against a floor of {statistics.mean(b for _, b in theirs):.2f}"
               f" (n={len(theirs)})" if theirs else "")
        print(f"| {s} | {len(rows)} | {parts} + 1 | {statistics.mean(t):.2f} [{min(t):.2f}, {max(t):.2f}] | {cmp} |")
    line = f"| pooled | {len(floors_all)} | | {statistics.mean(floors_all):.2f} | "
    if mine_all:
        line += (f"{statistics.mean(a for a, _ in mine_all):.2f} against {statistics.mean(b for _, b in mine_all):.2f}"
                 f" (n={len(mine_all)}; ratio {statistics.mean(a / b for a, b in mine_all):.2f})")
    print(line + " |")


if __name__ == "__main__":
    main()
