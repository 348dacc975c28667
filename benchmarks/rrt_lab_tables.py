"""Pool the per-scenario runs of benchmarks/rrt_lab.sh: Table 3 / pooled rows for both RRT-Connect baselines
beside the paper's RRT row, and the breakdown of how each episode ended (planner.csv).

    python benchmarks/rrt_lab_tables.py runs/rrt_lab     # writes runs/rrt_lab/{summary.md,records.csv,planner.csv}
"""
from __future__ import annotations

import csv
import sys
from collections import Counter
from pathlib import Path

from pushavoid_trl.evaluation.metrics import EpisodeRecord
from pushavoid_trl.evaluation.runner import read_records
from pushavoid_trl.evaluation.tables import scenario_table

PAPER_RRT = dict(harvest=53.8, collision=27.9, time=14.83)  # Table 4 / Figure 12, lab pooled
SCENARIOS = ("single_flexible", "multi_flexible", "rigid", "hybrid")
METHODS = ("rrt_connect", "rrt_connect_push")
LABEL = {"rrt_connect": "rrt_connect (paper's: perceived goal, whole path planned)",
         "rrt_connect_push": "rrt_connect_push (extra: planned pre-grasp, straight push to the fruit)"}


def load(root: Path) -> tuple[list[EpisodeRecord], list[dict]]:
    recs, plans = [], []
    for s in SCENARIOS:
        d = root / s
        if not (d / "records.csv").is_file():
            continue
        recs += read_records(d / "records.csv")
        if (d / "planner.csv").is_file():
            plans += list(csv.DictReader(open(d / "planner.csv")))
    return recs, plans


def main(root: Path) -> str:
    recs, plans = load(root)
    scen = [s for s in SCENARIOS if any(r.scenario == s for r in recs)]
    methods = [m for m in METHODS if any(r.method == m for r in recs)]
    t3 = scenario_table(recs, methods, scen, "localized")  # the evaluator's own Table 3 (Wilson CIs)
    lines = [f"# RRT-Connect baselines, lab scenarios {scen}, {len(recs) // max(len(methods), 1)} paired episodes per method",
             "", "## Pooled (beside the paper's RRT row)", "",
             "| method | n | harvest % | grasp % | harmful collision % (of harvests) | time s (localized) |",
             "|---|---|---|---|---|---|",
             f"| paper RRT-Connect (Table 4) | 80 | {PAPER_RRT['harvest']} | 66.2 | {PAPER_RRT['collision']} | {PAPER_RRT['time']} |"]
    for m in methods:
        rs = [r for r in recs if r.method == m and r.localized]
        hv = [r for r in rs if r.harvested]
        col = (100.0 * sum(r.harmful_collision for r in hv) / len(hv)) if hv else float("nan")
        lines.append(f"| {LABEL[m]} | {len(rs)} | {100.0 * len(hv) / max(len(rs), 1):.1f} | "
                     f"{100.0 * sum(r.grasped for r in rs) / max(len(rs), 1):.1f} | {col:.1f} ({sum(r.harmful_collision for r in hv)}/{len(hv)}) | "
                     f"{sum(r.time_s for r in rs) / max(len(rs), 1):.2f} |")
    lines += ["", "## Per scenario (harvest %, harmful collision % of harvests, time s)", ""]
    lines += ["| method | " + " | ".join(scen) + " |", "|---|" + "---|" * len(scen)]
    for m in methods:
        cells = []
        for s in scen:
            rs = [r for r in recs if r.method == m and r.scenario == s and r.localized]
            hv = [r for r in rs if r.harvested]
            col = (100.0 * sum(r.harmful_collision for r in hv) / len(hv)) if hv else float("nan")
            cells.append(f"{100.0 * len(hv) / max(len(rs), 1):.0f} / {col:.0f} / {sum(r.time_s for r in rs) / max(len(rs), 1):.1f}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += ["", "## How each episode ended (planner.csv)", "",
              "| method | outcome | episodes | flexible blockers (median) | rigid blockers (median) |", "|---|---|---|---|---|"]
    by_seed = {(r.method, r.scenario, r.seed): r for r in recs}
    for m in methods:
        outcome = Counter()
        blk = {}
        for p in plans:
            if p["method"] != m:
                continue
            r = by_seed[(m, p["scenario"], int(p["seed"]))]
            if p["reason"] != "none":
                key = f"failed: {p['reason']}"
            elif r.harvested:
                key = "path found, harvested"
            elif r.grasped:
                key = "path found, grasped, not placed"
            else:
                key = "path found, grasp failed"
            outcome[key] += 1
            blk.setdefault(key, []).append((int(p.get("block_flexible", 0) or 0), int(p.get("block_rigid", 0) or 0)))
        for k, n in sorted(outcome.items()):
            f = sorted(b[0] for b in blk[k])
            rg = sorted(b[1] for b in blk[k])
            lines.append(f"| {m} | {k} | {n} | {f[len(f) // 2]} | {rg[len(rg) // 2]} |")
        fl_only = sum(1 for p in plans if p["method"] == m and p["reason"] == "goal_in_collision"
                      and int(p.get("block_rigid", 0) or 0) == 0)
        if m == "rrt_connect":
            lines.append(f"| {m} | of the goal_in_collision: blocked by flexible Gaussians only | {fl_only} | | |")
    out = "\n".join(lines) + "\n"
    (root / "summary.md").write_text(out)
    t3.to_csv(root / "table3.csv")
    return out


if __name__ == "__main__":
    print(main(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/rrt_lab")))
