"""How a learned actor's harmful harvests turn severe: which of four ways each first severe entrapment starts.

Reads an evaluation's ``records.csv``, reruns each harvested trial of ``--method`` whose record has a harmful
collision on one env per episode (``orchard_episode``'s seeding: ``make_method_env`` + ``seed_pipeline``), logs per
step the executed primitive, the phase and the task's own entrapment bookkeeping (the run of steps with a branch
in the cage, and whether the fingers closed on it), and sorts each trial by its first severe step:

* ``held open``: in the cage for 1 s (``severe_entrapment_s``) while the actor kept commanding 'open' on fingers
  that a branch holds (more than ``open_patience`` of the run's steps are 'open');
* ``in the cage for 1 s``: the same, with the arm moving;
* ``closed on it``: the fingers closed with the branch in the cage;
* ``slid in after the close``: the branch entered the cage only after the close, while the fingers were still
  settling on the fruit (the first severe step is the run's first step, in the placing phase).

An evaluation that ran batched rounds the batched actor's and map's float ops differently, so a rerun can end
differently from its record; the ``rerun`` column says how it ended.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/harmful_kinds.py --records
docs/figures/records_validation_bc_s13.csv --method bc --gripper-mask '{"open_patience": 12}'``
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import Counter
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/: its sibling bc_failures.py
from bc_failures import rerun_steps  # noqa: E402

from pushavoid_trl.envs.orchard.task import PHASES  # noqa: E402
from pushavoid_trl.kinematics import PRIMITIVE_NAMES  # noqa: E402
from pushavoid_trl.transforms.gripper_mask import GripperNoOpMask  # noqa: E402


def trace(method: str, scenario: str, seed: int, checkpoint: str, options: dict, max_steps: int) -> dict:
    steps = []
    for env, nxt in rerun_steps(method, scenario, seed, checkpoint, max_steps, **options):
        task = env.base_env.task  # the privileged bookkeeping this diagnostic reads
        steps.append({"primitive": PRIMITIVE_NAMES[int(nxt["shield", "action_index"].reshape(()))],
                      "phase": PHASES[int(nxt["task", "phase"].reshape(()))],
                      "severe": bool(nxt["info", "severe_entrapment"].reshape(())),
                      "caught": bool(task._caught), "run": int(task._entrap_run)})
    return {"steps": steps, "harvested": bool(nxt["info", "harvested"].reshape(())),
            "collision": bool(nxt["info", "episode_collision"].reshape(()))}


def first_severe(steps: list[dict]) -> int | None:
    return next((i for i, s in enumerate(steps) if s["severe"]), None)


def kind(steps: list[dict], open_patience: int) -> str:
    first = first_severe(steps)
    if first is None:
        return "no severe step"
    s = steps[first]
    if s["caught"]:
        return "slid in after the close" if s["run"] == 1 and s["phase"] == "placing" else "closed on it"
    run = steps[first - s["run"] + 1: first + 1]
    return "held open" if sum(r["primitive"] == "open" for r in run) > open_patience else "in the cage for 1 s"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--records", required=True, help="an evaluation's records.csv")
    p.add_argument("--method", default="bc")
    p.add_argument("--checkpoint", default=None, help="default: assets/checkpoints/<method>.pt")
    p.add_argument("--gripper-mask", default="{}", help="GripperNoOpMask keywords as JSON, e.g. '{\"open_patience\": 12}'")
    p.add_argument("--max-steps", type=int, default=600)
    a = p.parse_args()
    torch.set_num_threads(1)
    ckpt = a.checkpoint or str(Path(__file__).resolve().parents[1] / "assets" / "checkpoints" / f"{a.method}.pt")
    mask = json.loads(a.gripper_mask)
    open_patience = GripperNoOpMask(**mask).open_patience
    with open(a.records) as f:
        rows = [r for r in csv.DictReader(f) if r["method"] == a.method and r["harvested"] == "True"
                and r["harmful_collision"] == "True"]
    if not rows:
        raise SystemExit(f"{a.records}: no harmful {a.method!r} harvest")
    print(f"{a.records}: {len(rows)} harmful harvests of {a.method!r} ({ckpt}, gripper mask {mask or 'default'})")
    print("| scenario | seed | rerun | first severe step | phase | kind |")
    print("|---|---|---|---|---|---|")
    kinds: Counter = Counter()
    for r in rows:
        out = trace(a.method, r["scenario"], int(r["seed"]), ckpt, {"gripper_mask": mask}, a.max_steps)
        k = kind(out["steps"], open_patience)
        first = first_severe(out["steps"])
        rerun = ("harvested" if out["harvested"] else "not harvested") + (", harmful" if out["collision"] else "")
        phase = out["steps"][first]["phase"] if first is not None else "-"
        print(f"| {r['scenario']} | {r['seed']} | {rerun} | {first} | {phase} | {k} |", flush=True)
        kinds[k] += 1
    print()
    for k, n in kinds.most_common():
        print(f"{n:3d}  {k}")


if __name__ == "__main__":
    main()
