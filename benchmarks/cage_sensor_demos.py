"""What a collection with ``cage_sensor=true`` shows the cage sensor doing: how often a branch is in the cage, and
whether the 'close' commands came with one there, in the clean harvests (what filtered BC clones) and in the
harmful ones (what it drops).

Run: ``.venv/bin/python benchmarks/cage_sensor_demos.py data/self/cs_0 data/self/cs_1`` (each a
``recipes/collect_expert.py ... cage_sensor=true`` out_dir; the stored rows are harvests only when
``only_successful``).
"""
from __future__ import annotations

import argparse
import csv
from collections import defaultdict
from pathlib import Path

import torch

from pushavoid_trl.algorithms.ae_td3 import harmful_episodes, read_buffer_folder
from pushavoid_trl.kinematics import CLOSE
from pushavoid_trl.transforms.cage_sensor import CAGE_SENSOR_KEY


def rows(folder: Path) -> list[dict]:
    """One row per stored episode: its family, whether harmful, its steps, sensor-on steps and closes."""
    data = read_buffer_folder(folder, str(folder))
    if CAGE_SENSOR_KEY not in data.keys():
        raise SystemExit(f"{folder}: no {CAGE_SENSOR_KEY!r} entry (collect with cage_sensor=true)")
    family = {int(r["episode"]): r["scenario"] for r in csv.DictReader(open(folder / "episodes.csv"))}
    harmful = harmful_episodes(folder)
    episode = data["episode"].reshape(-1)
    sensor = data[CAGE_SENSOR_KEY].reshape(-1) > 0.5
    close = data["expert_index"].reshape(-1) == CLOSE  # the primitive the shield ran (labels=learner)
    out = []
    for e in episode.unique().tolist():
        m = episode == e
        out.append({"family": family[e], "harmful": e in harmful, "steps": int(m.sum()),
                    "sensor_on": int((m & sensor).sum()), "closes": int((m & close).sum()),
                    "closes_sensor_on": int((m & close & sensor).sum())})
    return out


def table(all_rows: list[dict]) -> None:
    groups: dict[tuple, list] = defaultdict(list)
    for r in all_rows:
        groups[(r["family"], "harmful" if r["harmful"] else "clean")].append(r)
    print("| family | harvests | steps | sensor on (% of steps) | episodes with the sensor on | 'close' commands "
          "| of them with the sensor on |")
    print("|---|---|---|---|---|---|---|")
    for (family, kind), rs in sorted(groups.items()):
        steps, on = sum(r["steps"] for r in rs), sum(r["sensor_on"] for r in rs)
        closes, closes_on = sum(r["closes"] for r in rs), sum(r["closes_sensor_on"] for r in rs)
        print(f"| {family} | {len(rs)} {kind} | {steps} | {on} ({100 * on / steps:.1f}%) "
              f"| {sum(r['sensor_on'] > 0 for r in rs)} | {closes} | {closes_on} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    table([r for f in args.folders for r in rows(f)])


if __name__ == "__main__":
    main()
