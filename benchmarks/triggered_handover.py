"""What happens after a branch first enters the finger cage? The learner drives an evaluation trial until the task's
detector (``info/entrapment``) first fires, then the expert takes over from that state (``TriggeredHandoverPolicy``;
the rule, or with ``--lookahead`` its rehearsals from that state, ``PushAndGraspExpert.replay_history``) and drives
to the end; or, with ``--reflex``, a fixed back-off sequence runs and the learner drives on (``CageReflex``).

If the hand-over episodes harvest cleanly where the learner alone collided, the expert knows what to do once the
cage holds a branch (a reactive teacher for an actor that reads ``cage_sensor``); if the reflex episodes do, an
in-hand sensor alone would buy that much (docs/agents.md, "Session 23" and "Session 24").

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/triggered_handover.py --records
docs/figures/records_validation2_ae_td3_shipped_s22.csv --scenario multi_flexible [--lookahead | --reflex
-x,-x,-x,-x,-x] --out part.jsonl`` (one env an episode, ``orchard_episode``'s seeding), then ``--table part.jsonl
[...] --records <the same records>``.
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

from pushavoid_trl.evaluation.methods import load_actor  # noqa: E402
from pushavoid_trl.evaluation.metrics import record_from_rollout  # noqa: E402
from pushavoid_trl.evaluation.runner import LOCALIZED_KEY, kept_step  # noqa: E402
from pushavoid_trl.modules.dagger import TriggeredHandoverPolicy  # noqa: E402
from pushavoid_trl.modules.expert import ExpertConfig, PushAndGraspExpert  # noqa: E402
from pushavoid_trl.modules.reflex import CageReflex  # noqa: E402
from pushavoid_trl.transforms.cage_sensor import ENTRAPMENT_KEY  # noqa: E402

MAX_STEPS = 600
TRIGGER = ENTRAPMENT_KEY  # the task's cage detector


def episode(scenario: str, seed: int, checkpoint: str, lookahead: bool = False, reflex: list[str] | None = None,
            max_reflexes: int = 1) -> dict:
    policies = []

    def make_policy(env):
        if reflex:
            policies.append(CageReflex(load_actor(checkpoint, env)[0], reflex, trigger_key=TRIGGER,
                                       max_reflexes=max_reflexes))
            return policies[-1]
        expert = PushAndGraspExpert(env, action_key="expert_index", pref_key="expert_action",
                                    config=ExpertConfig(lookahead=lookahead))
        policies.append(TriggeredHandoverPolicy(expert, load_actor(checkpoint, env)[0], trigger_key=TRIGGER,
                                                label_key="expert_action"))
        return policies[-1]

    steps = [kept_step(nxt).clone()
             for _, nxt in rerun_steps("ae_td3", scenario, seed, checkpoint, MAX_STEPS, make_policy=make_policy)]
    r = record_from_rollout(torch.stack(steps), method="ae_td3", scenario=scenario, seed=seed,
                            localized_key=LOCALIZED_KEY)
    if reflex:
        return {"scenario": scenario, "seed": seed, "harvested": r.harvested, "harmful": r.harmful_collision,
                "time_s": r.time_s, "handover_step": (policies[0].trigger_steps or [None])[0],
                "reflex": reflex, "reflex_steps": policies[0].trigger_steps}
    handover = policies[0].handover_step
    variant = policies[0].expert.plan_info.get("variant") if handover != float("inf") else None
    return {"scenario": scenario, "seed": seed, "harvested": r.harvested, "harmful": r.harmful_collision,
            "time_s": r.time_s, "handover_step": None if handover == float("inf") else int(handover),
            "lookahead": lookahead, "variant": variant}


def table(paths: list[str], records: str) -> None:
    rows = [json.loads(line) for p in paths for line in Path(p).read_text().splitlines() if line.strip()]
    base = {(r["scenario"], int(r["seed"])): r for r in csv.DictReader(open(records))}
    after = (f"reflex {','.join(rows[0]['reflex'])}" if rows and rows[0].get("reflex")
             else "lookahead" if rows and rows[0].get("lookahead") else "rule")
    print(f"| scenario | trials | learner alone: harvests (harmful) | learner, then from the first caged step the "
          f"{after}: harvests (harmful) | of them triggered | time, alone -> triggered |")
    print("|---|---|---|---|---|---|")
    for scen in sorted({r["scenario"] for r in rows}):
        rs = [r for r in rows if r["scenario"] == scen]
        b = [base[(scen, r["seed"])] for r in rs]
        bh = sum(x["harvested"] == "True" for x in b)
        bx = sum(x["harvested"] == "True" and x["harmful_collision"] == "True" for x in b)
        h = sum(r["harvested"] for r in rs)
        x = sum(r["harvested"] and r["harmful"] for r in rs)
        t0 = sum(float(x["time_s"]) for x in b) / len(b)
        t1 = sum(r["time_s"] for r in rs) / len(rs)
        print(f"| {scen} | {len(rs)} | {bh} ({bx}) | {h} ({x}) | {sum(r['handover_step'] is not None for r in rs)} "
              f"| {t0:.2f} s -> {t1:.2f} s |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", required=True, help="an evaluation's records.csv: its trials are rerun")
    ap.add_argument("--scenario", default="multi_flexible")
    ap.add_argument("--checkpoint", default="assets/checkpoints/ae_td3.pt")
    ap.add_argument("--lookahead", action="store_true",
                    help="the expert rehearses its variants from the hand-over state (replay_history) before it drives")
    ap.add_argument("--reflex", help="instead of a hand-over, a CageReflex: comma-separated primitives the actor's "
                    "steps give way to when a branch is in the cage, e.g. -x,-x,-x,-x,-x")
    ap.add_argument("--max-reflexes", type=int, default=1, help="reflexes an episode (--reflex)")
    ap.add_argument("--part", type=int, default=0)
    ap.add_argument("--parts", type=int, default=1)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--table", nargs="+", help="jsonl parts to tabulate against --records")
    args = ap.parse_args()
    if args.table:
        table(args.table, args.records)
        return
    torch.set_num_threads(1)
    trials = [r for r in csv.DictReader(open(args.records)) if r["scenario"] == args.scenario]
    with open(args.out, "w") as f:
        for r in trials[args.part::args.parts]:
            f.write(json.dumps(episode(args.scenario, int(r["seed"]), args.checkpoint, args.lookahead,
                                        args.reflex.split(",") if args.reflex else None, args.max_reflexes)) + "\n")
            f.flush()


if __name__ == "__main__":
    main()
