"""Push-and-grasp expert per scenario: harvest success, entrapment, severe entrapment, rigid contact, steps, time.

The scripted straight-in pilot runs on the same seeds in the same run as the baseline (``--no-baseline`` skips
it). Every episode is one seed: ``env.set_seed(seed)`` (``seed_pipeline`` through the full pipeline: the
detector noise and the map are reseeded too) then a rollout of at most 600 steps. ``--pipeline full`` runs
through ``pushavoid_trl.make_env`` (perception with the default detector noise, map, shield; the expert writes
its graded preference vector as the action). ``--out FILE`` appends one JSON line per episode, and
``--table FILE`` prints the table of such a file (chunked runs), with the issue-10 targets: at most 3
entrapment steps per episode on average on every scenario, severe entrapment in at most 2% of episodes,
harvest >= 98% (bare) / >= 95% (full), and where the expert's entrapment happens: its steps by the stage of
the expert's plan they served (``PushAndGraspExpert.stage``: approach waypoints, ``grasp``, ``place``). For the
expert it also counts the steps its robot touches the fruit before the final approach (``grasp``) begins, and
how far the fruit, still on its stem, was pushed from where it hung by then (``fruit_contact``, ``fruit_shift_mm``).
Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/expert_success.py [--episodes 20] [--pipeline full] [--no-camera]``
"""
from __future__ import annotations

import argparse
import collections
import json
import time

import numpy as np
import torch

import pushavoid_trl
from pushavoid_trl.envs import make_orchard_env, orchard_base
from pushavoid_trl.envs.orchard.scenarios import SCENARIOS
from pushavoid_trl.evaluation.seeding import seed_pipeline
from pushavoid_trl.modules.expert import ExpertConfig, PushAndGraspExpert
from pushavoid_trl.modules.pilot import ScriptedPilot


def run_episode(env, policy, seed: int, max_steps: int = 600) -> dict:
    seed_pipeline(env, seed)
    td = env.reset()
    steps = ent = sev = rig = 0
    orchard = orchard_base(env)
    fruit_body = orchard.physics.bind(orchard.task.fruit.body)
    hung_at = np.array(fruit_body.xpos)
    touch, shift = 0, 0.0
    by_stage = {"entrapment": collections.Counter(), "severe": collections.Counter()}
    t0 = time.perf_counter()
    with torch.no_grad():
        while True:
            td = env.step(policy(td))
            nxt = td["next"]
            steps += 1
            e, s = int(nxt["info", "entrapment"]), int(nxt["info", "severe_entrapment"])
            ent += e
            sev += s
            rig += int(nxt["info", "rigid_contact"])
            if isinstance(policy, PushAndGraspExpert):  # which part of the expert's plan the step served
                by_stage["entrapment"][policy.stage] += e
                by_stage["severe"][policy.stage] += s
                if policy.stage not in ("grasp", "place"):  # before the final approach: the fruit is not its to touch
                    touch += orchard.task.robot_fruit_contact(orchard.physics)
                    shift = max(shift, float(np.linalg.norm(np.array(fruit_body.xpos) - hung_at)))
            if bool(nxt["done"]) or steps >= max_steps:
                break
            td = nxt
    out = {"harvested": bool(nxt["info", "harvested"]), "steps": steps, "entrapment": ent, "severe": sev,
           "rigid": rig, "sim_time": float(nxt["info", "sim_time"]), "wall": time.perf_counter() - t0}
    if isinstance(policy, PushAndGraspExpert):  # the planned path's clearance to rigid geometry (m)
        out["clearance"] = float(policy.plan_info.get("clearance", float("nan")))
        out["grasp_height"] = float(policy.plan_info.get("candidate", {}).get("e_final", float("nan")))
        out.update({f"{k}_by_stage": {st: n for st, n in c.items() if n} for k, c in by_stage.items()})
        out.update(fruit_contact=touch, fruit_shift_mm=1e3 * shift)
        if "variant" in policy.plan_info:  # lookahead: the plan it rehearsed and kept, and how many it rehearsed
            out["variant"] = policy.plan_info["variant"]
            out["rehearsals"] = len(policy.rehearsals)
    return out


def print_stage_table(rows: list[dict]) -> None:
    """Entrapment and severe-entrapment steps per episode by the expert's stage (rows with ``*_by_stage``)."""
    ex = [r for r in rows if r["policy"] == "expert" and "entrapment_by_stage" in r]
    if not ex:
        return
    stages = sorted({st for r in ex for st in r["entrapment_by_stage"]})
    print("\nExpert entrapment / severe-entrapment steps per episode, by the stage of its plan the step served\n")
    print("| scenario | " + " | ".join(stages) + " |")
    print("|---|" + "---|" * len(stages))
    for name in SCENARIOS:
        sc_rows = [r for r in ex if r["scenario"] == name]
        if sc_rows:
            cells = [f"{np.mean([r['entrapment_by_stage'].get(st, 0) for r in sc_rows]):.1f} / "
                     f"{np.mean([r['severe_by_stage'].get(st, 0) for r in sc_rows]):.1f}" for st in stages]
            print(f"| {name} | " + " | ".join(cells) + " |")


def summarise(rows: list[dict]) -> dict:
    h = np.array([r["harvested"] for r in rows])
    st = np.array([r["sim_time"] for r in rows])
    return {
        "harvest": f"{h.sum()}/{len(h)} ({100 * h.mean():.0f}%)",
        "harvest_rate": float(h.mean()),
        "entrap": np.mean([r["entrapment"] for r in rows]),
        "severe": np.mean([r["severe"] for r in rows]),
        "severe_eps": sum(r["severe"] > 0 for r in rows),
        "rigid": np.mean([r["rigid"] for r in rows]),
        "rigid_eps": sum(r["rigid"] > 0 for r in rows),
        "steps": np.mean([r["steps"] for r in rows]),
        "sim_time": st[h].mean() if h.any() else float("nan"),
        "wall": np.mean([r["wall"] for r in rows]),
        # the expert's, before its final approach (older --out files and the pilot lack them: n/a)
        "fruit_contact": np.mean([r.get("fruit_contact", np.nan) for r in rows]),
        "fruit_shift": np.max([r.get("fruit_shift_mm", np.nan) for r in rows]),
    }


def print_table(table: list[tuple[str, str, dict]], header: str) -> None:
    print(f"\n{header}; per episode means; sim time over harvested episodes\n")
    print("| scenario | policy | harvest | entrapment steps | severe-entrapment steps | episodes with severe "
          "| rigid-contact steps | episodes with rigid contact | steps | sim time (s) | wall (s) "
          "| fruit-contact steps before the final approach | largest fruit shift by then (mm) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, label, s in table:
        print(f"| {name} | {label} | {s['harvest']} | {s['entrap']:.1f} | {s['severe']:.1f} | {s['severe_eps']} "
              f"| {s['rigid']:.1f} | {s['rigid_eps']} | {s['steps']:.0f} | {s['sim_time']:.2f} | {s['wall']:.1f} "
              f"| {s['fruit_contact']:.1f} | {s['fruit_shift']:.1f} |".replace("nan", "n/a"))


def check_targets(rows: list[dict], pipeline: str) -> list[str]:
    """The issue-10 targets for the expert's episodes (all scenarios pooled for harvest and severe)."""
    ex = [r for r in rows if r["policy"] == "expert"]
    if not ex:
        return []
    out = []
    for name in SCENARIOS:
        sc_rows = [r for r in ex if r["scenario"] == name]
        if sc_rows:
            m = np.mean([r["entrapment"] for r in sc_rows])
            out.append(f"{name}: {m:.2f} entrapment steps/episode (<= 3): {'PASS' if m <= 3 else 'FAIL'}")
    sev = np.mean([r["severe"] > 0 for r in ex])
    out.append(f"severe entrapment in {100 * sev:.1f}% of episodes (<= 2%): {'PASS' if sev <= 0.02 else 'FAIL'}")
    need = 0.98 if pipeline == "bare" else 0.95
    h = np.mean([r["harvested"] for r in ex])
    out.append(f"harvest {100 * h:.1f}% of {len(ex)} ({pipeline}, >= {100 * need:.0f}%): {'PASS' if h >= need else 'FAIL'}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    ap.add_argument("--pipeline", choices=("bare", "full"), default="bare")
    ap.add_argument("--no-camera", action="store_true", help="skip rendering (the fruit counts as localized)")
    ap.add_argument("--no-baseline", action="store_true", help="do not run the scripted pilot")
    ap.add_argument("--out", help="append one JSON line per episode to this file")
    ap.add_argument("--table", help="print the table and the targets of an --out file and exit")
    ap.add_argument("--shield", default="{}", help="JSON dict of make_env shield_options (full pipeline), "
                    "e.g. '{\"horizon\": 1}', for measuring shield variants")
    ap.add_argument("--expert", default="{}", help="JSON dict of ExpertConfig fields, e.g. "
                    "'{\"grasp_heights\": [0, -0.01, 0.01, -0.02, 0.02, -0.03, 0.03]}', for measuring expert variants")
    args = ap.parse_args()
    torch.set_num_threads(1)
    expert_cfg = ExpertConfig.from_mapping(json.loads(args.expert))
    if args.table:
        with open(args.table) as f:
            rows = [json.loads(line) for line in f if line.strip()]
        pipes = {r["pipeline"] for r in rows}
        table = [(n, p, summarise([r for r in rows if r["scenario"] == n and r["policy"] == p]))
                 for n in SCENARIOS for p in ("expert", "pilot")
                 if any(r["scenario"] == n and r["policy"] == p for r in rows)]
        print_table(table, f"{args.table}: pipeline {'/'.join(sorted(pipes))}, "
                           f"seeds {min(r['seed'] for r in rows)}..{max(r['seed'] for r in rows)}")
        for p in sorted(pipes):
            print("\n".join(check_targets([r for r in rows if r["pipeline"] == p], p)))
        print_stage_table(rows)
        return
    seeds = range(args.first_seed, args.first_seed + args.episodes)
    table, all_rows = [], []
    for name in args.scenarios:
        if args.pipeline == "full":
            env = pushavoid_trl.make_env(name, seed=0, shield=True, action="preference",
                                         shield_options=json.loads(args.shield))
            policies = {"expert": PushAndGraspExpert(env, action_key="expert_index", pref_key="action",
                                                          config=expert_cfg)}
        else:
            env = make_orchard_env(name, seed=0, render_camera=not args.no_camera)
            policies = {"expert": PushAndGraspExpert(env, config=expert_cfg)}
            if not args.no_baseline:
                policies["pilot"] = ScriptedPilot()
        for label, policy in policies.items():
            rows = []
            for s in seeds:
                r = {"scenario": name, "policy": label, "seed": s, "pipeline": args.pipeline, "shield": args.shield,
                     "expert": args.expert,
                     **run_episode(env, policy, s)}
                rows.append(r)
                print(json.dumps(r), flush=True)
                if args.out:
                    with open(args.out, "a") as f:
                        f.write(json.dumps(r) + "\n")
            all_rows += rows
            table.append((name, label, summarise(rows)))
        env.close()
    print_table(table, f"seeds {seeds.start}..{seeds.stop - 1}, pipeline {args.pipeline}, camera "
                       f"{'off' if args.no_camera else 'on'}")
    print("\n".join(check_targets(all_rows, args.pipeline)))
    print_stage_table(all_rows)


if __name__ == "__main__":
    main()
