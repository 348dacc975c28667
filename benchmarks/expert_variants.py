"""Expert push variants on the bare env, camera off: harvests, mean entrapment steps, episodes with severe
entrapment, mean rigid-contact steps and mean steps of the harvested episodes per scenario, for ExpertConfig
overrides given as JSON.

Run: ``.venv/bin/python benchmarks/expert_variants.py '{"base": {}, "open_below": {"open_below": true}}'
[--seeds 6] [--scenarios single_flexible multi_flexible hybrid random]``. docs/learning_signal.md records
the variants measured this way (all worse than the default push).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.envs.orchard.scenarios import SCENARIOS
from pushavoid_trl.modules.expert import ExpertConfig, PushAndGraspExpert


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("variants", help='JSON: {"name": {ExpertConfig field: value}}')
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--scenarios", nargs="+", default=["single_flexible", "multi_flexible", "hybrid", "random"],
                    choices=SCENARIOS)
    args = ap.parse_args()
    torch.set_num_threads(1)
    variants = json.loads(args.variants)
    envs = {s: make_orchard_env(s, seed=0, render_camera=False) for s in args.scenarios}
    print("| variant | scenario | harvested | entrapment steps | episodes with severe | rigid-contact steps | steps |")
    print("|---|---|---|---|---|---|---|")
    for name, kw in variants.items():
        t0 = time.perf_counter()
        for s, env in envs.items():
            rows = []
            for seed in range(args.seeds):
                ex = PushAndGraspExpert(env, config=ExpertConfig(**kw))
                env.set_seed(seed)
                td = env.reset()
                e = sv = r = 0
                with torch.no_grad():
                    for t in range(600):
                        td = env.step(ex(td))
                        n = td["next"]
                        e += int(n["info", "entrapment"])
                        sv += int(n["info", "severe_entrapment"])
                        r += int(n["info", "rigid_contact"])
                        if bool(n["done"]):
                            break
                        td = n
                rows.append((bool(n["info", "harvested"]), e, sv > 0, r, t + 1))
            print(f"| {name} | {s} | {sum(x[0] for x in rows)}/{len(rows)} | {np.mean([x[1] for x in rows]):.1f} | "
                  f"{sum(x[2] for x in rows)} | {np.mean([x[3] for x in rows]):.1f} | "
                  f"{np.mean([x[4] for x in rows if x[0]] or [float('nan')]):.0f} |", flush=True)
        print(f"<!-- {name}: {time.perf_counter() - t0:.0f} s -->", flush=True)


if __name__ == "__main__":
    main()
