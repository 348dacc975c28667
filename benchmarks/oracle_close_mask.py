"""How many harmful collisions would a perfect 'close' mask remove? An oracle bound, not a method.

The learned actors' commonest harmful collision is a close with a branch in the finger cage, and their own map
rarely shows that branch (``cage_visibility.py``). Before building perception for a mask that refuses 'close' while
a branch sits in the cage, this measures what the perfect version would buy: it reruns evaluation trials
(``orchard_episode``'s seeding, one env an episode, as ``harmful_kinds.py`` does) with 'close' masked whenever the
task's privileged detector (``info/entrapment``: a branch in the cage) fires, unless it is the last feasible
primitive, and counts harvests and harmful collisions as the evaluator does (``record_from_rollout``). The same
trials without the mask come from the records file (batched there: a near-tie can flip over 600 steps,
docs/speed.md), or from ``--no-mask``, the same one-env reruns without it.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/oracle_close_mask.py --records <records.csv> --method ae_td3
--checkpoint assets/checkpoints/ae_td3.pt --scenarios multi_flexible [--part 0 --parts 2] --out part0.jsonl``;
then ``--records <records.csv> --table part0.jsonl part1.jsonl`` (``--no-mask`` runs the control).
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/: its sibling bc_failures.py
from bc_failures import rerun_steps  # noqa: E402

from pushavoid_trl.evaluation.metrics import record_from_rollout  # noqa: E402
from pushavoid_trl.evaluation.runner import LOCALIZED_KEY, kept_step  # noqa: E402
from pushavoid_trl.kinematics import CLOSE  # noqa: E402

MAX_STEPS = 600


def mask_close_when_caged(td: TensorDict) -> TensorDict:
    """'close' infeasible while the task's detector has a branch in the cage (privileged), if anything else is."""
    caged = td.get(("info", "entrapment"), None)
    if caged is None:
        raise KeyError("oracle_close_mask: the step's input has no info/entrapment to mask 'close' on")
    mask = td["action_mask"].clone()
    others = mask.clone()
    others[..., CLOSE] = False
    block = caged.reshape(mask.shape[:-1]).bool() & others.any(-1)
    mask[..., CLOSE] &= ~block
    td["action_mask"] = mask
    return td


def rerun(method: str, scenario: str, seed: int, checkpoint: str, mask: bool = True) -> dict:
    steps, masked = [], 0

    def hook(td: TensorDict) -> TensorDict:
        nonlocal masked
        before = bool(td["action_mask"][..., CLOSE].any())
        if mask:
            td = mask_close_when_caged(td)
        masked += int(before and not bool(td["action_mask"][..., CLOSE].any()))
        return td

    for _, nxt in rerun_steps(method, scenario, seed, checkpoint, MAX_STEPS, before_policy=hook):
        steps.append(kept_step(nxt).clone())
    r = record_from_rollout(torch.stack(steps), method=method, scenario=scenario, seed=seed,
                            localized_key=LOCALIZED_KEY)
    return {"scenario": scenario, "seed": seed, "harvested": r.harvested, "harmful": r.harmful_collision,
            "time_s": r.time_s, "close_masked_steps": masked}


def table(paths: list[str], records: str | None) -> None:
    rows = [json.loads(line) for p in paths for line in Path(p).read_text().splitlines() if line.strip()]
    base = {}
    if records:
        base = {(r["scenario"], int(r["seed"])): r for r in csv.DictReader(open(records))}
    print("| scenario | trials | harvests, no mask (harmful) | harvests, oracle close mask (harmful) | time, no mask -> mask |")
    print("|---|---|---|---|---|")
    for scen in sorted({r["scenario"] for r in rows}):
        rs = [r for r in rows if r["scenario"] == scen]
        b = [base[(scen, r["seed"])] for r in rs if (scen, r["seed"]) in base]
        bh = sum(x["harvested"] == "True" for x in b)
        bharm = sum(x["harvested"] == "True" and x["harmful_collision"] == "True" for x in b)
        bt = sum(float(x["time_s"]) for x in b) / max(len(b), 1)
        h = sum(r["harvested"] for r in rs)
        harm = sum(r["harvested"] and r["harmful"] for r in rs)
        t = sum(r["time_s"] for r in rs) / len(rs)
        print(f"| {scen} | {len(rs)} | {bh} ({bharm}) | {h} ({harm}) | {bt:.2f} s -> {t:.2f} s |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", help="an evaluation's records.csv: its trials, and their outcome without the mask")
    ap.add_argument("--method", default="ae_td3")
    ap.add_argument("--checkpoint", default="assets/checkpoints/ae_td3.pt")
    ap.add_argument("--scenarios", nargs="*", default=None, help="only these scenarios' trials")
    ap.add_argument("--part", type=int, default=0)
    ap.add_argument("--parts", type=int, default=1)
    ap.add_argument("--out", default=None, help="jsonl to append one line per trial to")
    ap.add_argument("--no-mask", action="store_true", help="the control: the same one-env reruns, no mask")
    ap.add_argument("--table", nargs="*", default=None, help="jsonl files to pool into the table instead")
    a = ap.parse_args()
    if a.table:
        table(a.table, a.records)
        return
    if not a.records:
        ap.error("--records is required to pick the trials")
    torch.set_num_threads(1)
    trials = [(r["scenario"], int(r["seed"])) for r in csv.DictReader(open(a.records)) if r["method"] == a.method
              and (not a.scenarios or r["scenario"] in a.scenarios)]
    for scen, seed in trials[a.part::a.parts]:
        row = rerun(a.method, scen, seed, a.checkpoint, mask=not a.no_mask)
        print(json.dumps(row), flush=True)
        if a.out:
            with open(a.out, "a") as f:
                f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
