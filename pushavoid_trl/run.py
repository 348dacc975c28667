"""`make pilot`: one rendered episode of the scripted pilot in the orchard, its outcome, video and map.

Usage: ``python -m pushavoid_trl.run [scenario=single_flexible] [seed=0] [out=runs/pilot] [frame_every=1]
[max_steps=600]``
(Hydra-style ``key=value`` overrides; an unknown key is an error that names it).

The pilot drives the whole perception pipeline (``pushavoid_trl.make_env``, shield off: the pilot is
privileged and goes straight in), so the episode builds the semantic Gaussian map. It writes into ``out``:
``pilot_<scenario>_seed<seed>.mp4`` (or ``.gif``: the episode video of ``evaluation.video``, third-person
view, eye-in-hand depth, map render, overlay), ``..._map.ply`` (the final map as a 3DGS PLY) and
``..._map.png`` (the map as ellipses, two views).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import torch
from torchrl.envs.utils import step_mdp

from pushavoid_trl.envs.orchard.task import PHASES
from pushavoid_trl.evaluation.figures import map_figure
from pushavoid_trl.evaluation.video import EpisodeRecorder, video_extension
from pushavoid_trl.gaussians import export_ply
from pushavoid_trl.gaussians.ply import valid_gaussians
from pushavoid_trl.modules.pilot import ScriptedPilot
from pushavoid_trl.pipeline import make_env

DEFAULTS = {"scenario": "single_flexible", "seed": "0", "out": "runs/pilot", "frame_every": "1", "max_steps": "600"}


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
    every = int(cfg["frame_every"])
    if every < 1:
        raise SystemExit(f"frame_every={every}: need at least 1")
    torch.set_num_threads(1)  # small per-step tensors: extra threads only contend
    env = make_env(cfg["scenario"], int(cfg["seed"]), shield=False, action="index", max_steps=int(cfg["max_steps"]))
    pilot = ScriptedPilot()
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"pilot_{cfg['scenario']}_seed{cfg['seed']}"
    # 20 Hz control: every step a frame plays in real time
    recorder = EpisodeRecorder(env, stem.with_suffix(video_extension()), method="scripted pilot",
                               scenario=cfg["scenario"], fps=20.0 / every)
    td = env.reset()
    t0 = time.perf_counter()
    steps = 0
    ret = 0.0
    try:
        with torch.no_grad():
            while True:
                td = env.step(pilot(td))
                steps += 1
                nxt = td["next"]
                ret += float(nxt["reward"])
                if steps % every == 1 or every == 1 or bool(nxt["done"]):
                    recorder.add(td, nxt, steps)
                if bool(nxt["done"]):
                    break
                td = step_mdp(td)
        video = recorder.close()
    finally:
        recorder.abort()
    wall = time.perf_counter() - t0
    final_map = valid_gaussians(nxt["gaussians"])
    ply = export_ply(final_map, stem.with_name(stem.name + "_map.ply"))
    fig = map_figure(final_map, stem.with_name(stem.name + "_map.png"),
                     title=f"pilot, {cfg['scenario']}, seed {cfg['seed']}: final map ({len(final_map)} Gaussians)")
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
        "gaussians": len(final_map),
        "video": str(video),
        "map": str(ply),
        "map_figure": str(fig),
    }
    print("pilot episode:", " ".join(f"{k}={v}" for k, v in outcome.items()))
    env.close()
    return outcome


if __name__ == "__main__":
    main()
