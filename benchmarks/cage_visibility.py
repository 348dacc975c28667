"""Does the robot's own map see a branch in the finger cage when the actor closes the fingers?

A mask that refuses 'close' while a branch sits in the cage would stop the cloned actor's commonest harmful kind
("closed on it", ``benchmarks/harmful_kinds.py``), but only if perception sees that branch. This reruns an
evaluation's harvested trials of ``--method`` (one env an episode, ``orchard_episode``'s seeding, as
``harmful_kinds.py`` does) and, on the observation each 'close' command was chosen from, compares the task's own
detector (a branch in the cage cylinder: privileged truth) with the map: the valid Gaussians labelled ``flexible``
(``sem > 0.5``, optionally ``hits >= 2``) whose means lie in the same cylinder, taken in the wrist frame of the arm's
FK (``x`` in [0.03, 0.115] m along the approach, radius the cage's inner radius at the current closure less 3 mm).

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/cage_visibility.py --records
docs/figures/records_validation_bc_open_patience2_s20.csv --method bc [--part 0 --parts 2]``; two parts on two
cores, then ``--table part0.jsonl part1.jsonl``.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/: its sibling bc_failures.py
from bc_failures import rerun_steps  # noqa: E402

from pushavoid_trl.conventions import classes  # noqa: E402
from pushavoid_trl.conventions import gripper as G  # noqa: E402
from pushavoid_trl.kinematics import CLOSE, ArmKinematics  # noqa: E402

DETECTOR_X = (0.03, 0.115)  # m, the task's entrapment detector along the wrist's x (entities.Gripper)
KIN = ArmKinematics(dtype=torch.float64)


def flexible_in_cage(nxt, min_hits: int) -> int:
    """Valid flexible Gaussians of the map inside the cage cylinder at this observation's closure."""
    W = KIN.wrist_pose(nxt["arm", "joint_pos"].reshape(4).double())
    inv = torch.linalg.inv(W)
    p = nxt["gaussians", "mean"].double() @ inv[:3, :3].T + inv[:3, 3]
    closure = float(nxt["gripper", "state"].reshape(()))
    r_det = max(G.R_OPEN - G.TRAVEL * closure - G.FINGER_RADIUS - 0.003, 1e-4)
    inside = (nxt["gaussians", "valid"] & (p[:, 0] > DETECTOR_X[0]) & (p[:, 0] < DETECTOR_X[1])
              & (p[:, 1:].norm(dim=1) < r_det) & (nxt["gaussians", "sem"][:, classes.FLEXIBLE] > 0.5)
              & (nxt["gaussians", "hits"] >= min_hits))
    return int(inside.sum())


def closes(method: str, scenario: str, seed: int, checkpoint: str, max_steps: int) -> list[dict]:
    """One row per 'close' command: the truth and the map's count on the observation it was chosen from."""
    out, before = [], None
    for env, nxt in rerun_steps(method, scenario, seed, checkpoint, max_steps):
        if before is not None and int(nxt["shield", "action_index"].reshape(())) == CLOSE:
            out.append({"scenario": scenario, "seed": seed, **before})
        before = {"truth": bool(env.base_env.task._entrapment),  # the privileged detector this diagnostic reads
                  "map": flexible_in_cage(nxt, 1), "map_hits2": flexible_in_cage(nxt, 2)}
    return out


def table(rows: list[dict]) -> None:
    print(f"{len(rows)} 'close' commands, {sum(r['truth'] for r in rows)} of them with a branch in the cage (the task's detector)")
    print("| map count | threshold | branch in the cage: seen | no branch: false alarms |")
    print("|---|---|---|---|")
    for key in ("map", "map_hits2"):
        for thr in (1, 2, 5):
            pos = [r for r in rows if r["truth"]]
            neg = [r for r in rows if not r["truth"]]
            tp, fp = sum(r[key] >= thr for r in pos), sum(r[key] >= thr for r in neg)
            print(f"| {'any hits' if key == 'map' else 'hits >= 2'} | >= {thr} | {tp}/{len(pos)} | {fp}/{len(neg)} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--records", help="an evaluation's records.csv")
    p.add_argument("--method", default="bc")
    p.add_argument("--checkpoint", default=None, help="default: assets/checkpoints/<method>.pt")
    p.add_argument("--part", type=int, default=0)
    p.add_argument("--parts", type=int, default=1)
    p.add_argument("--out", type=Path, default=None, help="write the rows as JSON lines (for --table)")
    p.add_argument("--table", nargs="*", type=Path, help="print the table of earlier --out files instead")
    p.add_argument("--max-steps", type=int, default=600)
    a = p.parse_args()
    if a.table:
        table([json.loads(line) for f in a.table for line in f.read_text().splitlines()])
        return
    torch.set_num_threads(1)
    ckpt = a.checkpoint or str(Path(__file__).resolve().parents[1] / "assets" / "checkpoints" / f"{a.method}.pt")
    with open(a.records) as f:
        trials = [r for r in csv.DictReader(f) if r["method"] == a.method and r["harvested"] == "True"]
    rows = []
    for r in trials[a.part::a.parts]:
        rows += closes(a.method, r["scenario"], int(r["seed"]), ckpt, a.max_steps)
    if a.out:
        a.out.write_text("".join(json.dumps(r) + "\n" for r in rows))
    table(rows)


if __name__ == "__main__":
    main()
