"""How often a cloned actor executes the expert's primitive on expert states: the imitation's per-step fidelity.

On every transition of a demo folder (``recipes/collect_expert.py`` out_dir), both the expert's stored preference
vector and the actor's output go through what the shield does with them, the argmax over the primitives feasible
at that step (``action_mask``), and the two primitives are compared. Printed per actor: the share of steps that
agree, overall, per demo scenario (the folder's ``episodes.csv``) and per expert primitive (recall), plus the
actor's most common substitute for each primitive. Since the expert grades every motion by how far it advances
its current target (``modules.expert.graded_preference``), a staircase taken in another order is not an error:
"advances" counts the steps whose choice the expert grades above 0 (its own choice, or a motion towards its
target). A folder the actor was trained on measures fit; one collected
on other seeds (``first_episode=`` beyond the training shards) measures what it generalises to.

Run: ``.venv/bin/python benchmarks/bc_agreement.py --demos data/expert/heldout --checkpoint assets/checkpoints/bc.pt
[--checkpoint other.pt ...]``
"""
from __future__ import annotations

import argparse
import collections
import csv
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from pushavoid_trl.algorithms.ae_td3 import read_buffer_folder
from pushavoid_trl.checkpoint import load_actor_file
from pushavoid_trl.evaluation.methods import build_actor, saved_primitive_history
from pushavoid_trl.kinematics import PRIMITIVE_NAMES
from pushavoid_trl.objectives.bc import masked_choice
from pushavoid_trl.transforms.previous_primitive import primitive_history_from_transitions


def actor_choices(checkpoint: Path, data: TensorDict, batch: int = 4096) -> torch.Tensor:
    saved = load_actor_file(checkpoint)
    cfg = saved["config"]
    history = saved_primitive_history(saved)
    actor = build_actor(saved["algo"], data["observation"].shape[-1], Bounded(-1.0, 1.0, (8,)), cfg["model"],
                        previous_primitive=bool(cfg["algo"].get("previous_primitive", False)),
                        primitive_history=history)
    if history > 1:  # the last K executed primitives, as the env would have written them
        data = primitive_history_from_transitions(data.clone(False), history)
    actor.load_state_dict(saved["actor"])
    actor.eval()
    keys = [k for k in actor.in_keys]
    missing = [k for k in keys if k not in data.keys(True)]
    if missing:
        raise KeyError(f"{checkpoint}: the demos lack {missing}, which the actor reads")
    out = []
    with torch.no_grad():
        for i in range(0, data.numel(), batch):
            td = data[i:i + batch].select(*keys).clone()
            out.append(masked_choice(actor(td)["action"], data["action_mask"][i:i + batch].bool()))
    return torch.cat(out)


def episode_scenarios(folder: Path) -> dict[int, str]:
    path = folder / "episodes.csv"
    if not path.exists():
        return {}
    with open(path) as f:
        return {int(r["episode"]): r["scenario"] for r in csv.DictReader(f)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=Path, required=True)
    ap.add_argument("--checkpoint", type=Path, action="append", required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = read_buffer_folder(args.demos, "--demos")
    if "action_mask" not in data.keys():
        raise KeyError(f"{args.demos}: no 'action_mask' entry (the feasible primitives the shield ranks)")
    expert = masked_choice(data["action"].float(), data["action_mask"].bool())
    scen_of = episode_scenarios(args.demos)
    episodes = data["episode"].reshape(-1).tolist() if "episode" in data.keys() else [None] * data.numel()
    scen = [scen_of.get(e, "?") for e in episodes]
    print(f"{args.demos}: {data.numel()} transitions, {len(set(episodes))} episodes")
    for ckpt in args.checkpoint:
        picked = actor_choices(ckpt, data)
        agree = picked == expert
        advances = data["action"].float().gather(-1, picked[:, None])[:, 0] > 0
        print(f"\n{ckpt}: the expert's primitive on {100 * agree.float().mean():.1f}% of steps, one the expert "
              f"grades above 0 on {100 * advances.float().mean():.1f}%")
        rows = collections.defaultdict(list)
        for s, a, v in zip(scen, agree.tolist(), advances.tolist()):
            rows[s].append((a, v))
        print("| scenario | steps | agree (%) | advances (%) |\n|---|---|---|---|")
        for s in sorted(rows):
            n = len(rows[s])
            print(f"| {s} | {n} | {100 * sum(a for a, _ in rows[s]) / n:.1f} | {100 * sum(v for _, v in rows[s]) / n:.1f} |")
        print("\n| expert primitive | steps | agree (%) | most common other choice |\n|---|---|---|---|")
        for k, name in enumerate(PRIMITIVE_NAMES):
            sel = expert == k
            n = int(sel.sum())
            if n == 0:
                continue
            wrong = picked[sel & ~agree]
            other = PRIMITIVE_NAMES[int(wrong.mode().values)] if wrong.numel() else "-"
            print(f"| {name} | {n} | {100 * agree[sel].float().mean():.1f} | {other} |")


if __name__ == "__main__":
    main()
