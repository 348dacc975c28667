"""How much of a demonstration collection's clean harvests are loops: per scenario, the steps stored and the steps
``algo.bc.loop_erase`` keeps (``pushavoid_trl.algorithms.ae_td3.erase_loops``), at each gripper grid asked for,
how many 'open' and 'close' labels survive, and how often the shield masked a Cartesian move at the kept and the
erased steps.

Run: ``.venv/bin/python benchmarks/loop_share.py data/self/dp_lab320 [--gripper-steps 0 0.01]`` (a few seconds a
collection; the out_dir of ``recipes/collect_expert.py``, with its ``buffer/`` and ``episodes.csv``).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch
from demo_stats import harvested, read_episodes

from pushavoid_trl.algorithms.ae_td3 import drop_harmful_episodes, erase_loops, loop_erased_rows, read_buffer_folder
from pushavoid_trl.kinematics import CLOSE, OPEN

CARTESIAN = 6  # the primitives before 'open' and 'close' (kinematics.PRIMITIVE_NAMES)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demos", type=Path, help="a recipes/collect_expert.py out_dir")
    ap.add_argument("--gripper-steps", type=float, nargs="+", default=[0.0, 0.01])
    args = ap.parse_args()
    episodes = read_episodes(args.demos)
    scenario = {int(r["episode"]): r["scenario"] for r in episodes}
    # BC's own filter for harmful episodes (a row with no counts is not clean), then the harvests among the rest
    data = drop_harmful_episodes(read_buffer_folder(args.demos, "demos"), args.demos, "demos")
    kept_harvests = torch.tensor(sorted(int(r["episode"]) for r in episodes if harvested(r)))
    data = data[torch.isin(data["episode"].reshape(-1), kept_harvests)]
    print(f"{args.demos}: {data['episode'].unique().numel()} clean harvests, {data.numel()} steps")
    print("| scenario | steps | " + " | ".join(f"kept at gripper step {g:g}" for g in args.gripper_steps) + " |")
    print("|---|---|" + "---|" * len(args.gripper_steps))
    kept = {g: erase_loops(data, args.demos, g) for g in args.gripper_steps}
    names = sorted({scenario[int(e)] for e in data["episode"].reshape(-1).tolist()})
    for name in [*names, "all"]:
        def rows(td):
            ep = td["episode"].reshape(-1).tolist()
            return sum(1 for e in ep if name == "all" or scenario[int(e)] == name)
        n = rows(data)
        print(f"| {name} | {n} | " + " | ".join(f"{rows(kept[g])} ({rows(kept[g]) / n:.1%})" for g in kept) + " |")
    # where the loops are: the share of steps at which the shield masked a Cartesian move, kept against erased
    g0 = args.gripper_steps[0]
    is_kept = torch.zeros(data.numel(), dtype=torch.bool)
    is_kept[loop_erased_rows(data, args.demos, g0)] = True
    masked = (~data["action_mask"][:, :CARTESIAN].bool()).any(-1)
    print(f"steps with a Cartesian move masked by the shield (gripper step {g0:g}), kept / erased:")
    for name in names:
        rows = torch.tensor([scenario[int(e)] == name for e in data["episode"].reshape(-1).tolist()])
        share = lambda sel: float(masked[sel].float().mean()) if bool(sel.any()) else float("nan")  # noqa: E731
        print(f"  {name}: {share(rows & is_kept):.1%} / {share(rows & ~is_kept):.1%}")
    for label, index in (("open", OPEN), ("close", CLOSE)):
        count = lambda td: int((td["action"].argmax(-1) == index).sum())  # noqa: E731
        print(f"{label!r} labels: {count(data)} stored, " + ", ".join(f"{count(kept[g])} kept at {g:g}" for g in kept))


if __name__ == "__main__":
    main()
