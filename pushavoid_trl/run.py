"""`make pilot`: one rendered episode of the scripted pilot in the orchard, and its outcome.

Usage: ``python -m pushavoid_trl.run [scenario=single_flexible] [seed=0] [out=runs/pilot]`` (Hydra-style
``key=value`` overrides; an unknown key is an error that names it).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import torch

from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.envs.orchard.task import PHASES
from pushavoid_trl.modules.pilot import ScriptedPilot

DEFAULTS = {"scenario": "single_flexible", "seed": "0", "out": "runs/pilot", "frame_every": "4"}


def parse_overrides(argv: list[str]) -> dict[str, str]:
    cfg = dict(DEFAULTS)
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep:
            raise SystemExit(f"expected key=value, got {arg!r}")
        if key not in DEFAULTS:
            raise SystemExit(f"unknown option {key!r}; known: {sorted(DEFAULTS)}")
        cfg[key] = value
    return cfg


def main(argv: list[str] | None = None) -> dict:
    cfg = parse_overrides(sys.argv[1:] if argv is None else argv)
    env = make_orchard_env(cfg["scenario"], seed=int(cfg["seed"]))
    pilot = ScriptedPilot()
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    frames = []
    td = env.reset()
    t0 = time.perf_counter()
    steps = 0
    ret = 0.0
    with torch.no_grad():
        while True:
            td = env.step(pilot(td))
            steps += 1
            nxt = td["next"]
            ret += float(nxt["reward"])
            if steps % int(cfg["frame_every"]) == 1:
                frames.append(env.task.render_overview(env.physics))
            if bool(nxt["done"]):
                break
            td = nxt
    wall = time.perf_counter() - t0
    frames.append(env.task.render_overview(env.physics))
    gif = out / f"pilot_{cfg['scenario']}_seed{cfg['seed']}.gif"
    imageio.mimsave(gif, frames, duration=0.05 * int(cfg["frame_every"]), loop=0)
    outcome = {
        "scenario": cfg["scenario"],
        "seed": int(cfg["seed"]),
        "harvested": bool(nxt["info", "harvested"]),
        "grasped": bool(nxt["info", "grasped"]),
        "steps": steps,
        "sim_time_s": round(float(nxt["info", "sim_time"]), 2),
        "final_phase": PHASES[int(nxt["task", "phase"])],
        "return": round(ret, 2),
        "truncated": bool(nxt["truncated"]),
        "wall_s": round(wall, 1),
        "video": str(gif),
    }
    print("pilot episode:", " ".join(f"{k}={v}" for k, v in outcome.items()))
    env.close()
    return outcome


if __name__ == "__main__":
    main()
