"""Where a learned actor's failed trials end: the last TCP position relative to the fruit, the phase, and the cycle
that its last 200 executed primitives run in.

A deterministic memoryless actor on the 1 cm primitive lattice fails in a recognisable way: it enters a 2-cycle
(state A -> primitive a -> state B -> primitive b -> A), a pair of opposite moves or open/close, and stays there
until the 600-step limit. This script counts those cycles, so that a change to imitation can be aimed at them.

It reads an evaluation's ``records.csv``, reruns each non-harvested trial of ``--method`` on one env per episode
(``orchard_episode``'s seeding: ``make_method_env`` + ``seed_pipeline``), and prints one markdown row per trial and
a count per kind. An evaluation that ran batched (``envs_per_worker > 1``) rounds the batched actor's and map's
float ops differently, which can flip a near-tie, so a rerun can end differently from its record; such rows say so.

``--loop-break R`` reruns each failed trial with the actor under ``modules.loop_break.LoopBreak(revisits=R)`` (the
evaluator's ``loop_break``), so a row then says whether the loop break harvests it.

``--by-grasp-height`` instead tabulates every trial of the records by the grasp offset that the expert plans for
its scene (``plan_info["candidate"]["e_final"]``, on the bare env: no episode is run), harvested or not.

``--demos FOLDER`` instead counts, per scenario, the demo episodes of a ``recipes/collect_expert.py`` folder in
which the expert opens more than once in the approach phase (a re-open at the fruit: its ``max_close_steps``
retry), i.e. how often the demos themselves show an open/close cycle.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bc_failures.py --records
docs/figures/records_validation_bc_s7.csv --method bc --checkpoint assets/checkpoints/bc.pt``
"""
from __future__ import annotations

import argparse
import csv
from collections import Counter
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from pushavoid_trl.algorithms.ae_td3 import read_buffer_folder
from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.envs.orchard.task import PHASES
from pushavoid_trl.evaluation.methods import checkpoint_env_options, load_policy, make_method_env
from pushavoid_trl.evaluation.seeding import seed_pipeline
from pushavoid_trl.kinematics import PRIMITIVE_NAMES
from pushavoid_trl.modules.expert import ExpertConfig, PushAndGraspExpert, approach_frame
from pushavoid_trl.modules.loop_break import LoopBreak

OPPOSITE = {frozenset(p) for p in (("+x", "-x"), ("+y", "-y"), ("+z", "-z"), ("open", "close"))}
TAIL = 200  # the steps whose primitives are classified


def cycle_kind(names: list[str]) -> str:
    """'open/close cycle', 'motion 2-cycle' (two opposite moves are >= 60% of the tail) or 'wander'."""
    top = Counter(names).most_common(2)
    if len(top) == 2 and frozenset((top[0][0], top[1][0])) in OPPOSITE and top[0][1] + top[1][1] >= 0.6 * len(names):
        return "open/close cycle" if {top[0][0], top[1][0]} == {"open", "close"} else "motion 2-cycle"
    return "wander"


def rerun_steps(method: str, scenario: str, seed: int, checkpoint: str, max_steps: int, before_policy=None,
                make_policy=None, **options):
    """Rerun one evaluation trial on one env (``orchard_episode``'s seeding), deterministically: yields
    ``(env, next)`` after every step, until done or ``max_steps``. ``before_policy(td) -> td`` (optional) edits
    each step's input first (``oracle_close_mask.py``); ``make_policy(env)`` (optional) builds another policy than
    the method's (``triggered_handover.py``); ``options`` go to ``make_method_env``."""
    env = make_method_env(method, scenario, seed, **{**checkpoint_env_options(checkpoint), **options})
    policy = (load_policy(method, env=env, checkpoint=checkpoint, seed=seed) if make_policy is None
              else make_policy(env))
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            seed_pipeline(env, seed, scene=False)
            td = env.reset()
            for _ in range(max_steps):
                if before_policy is not None:
                    td = before_policy(td)
                td = env.step(policy(td))
                yield env, td["next"]
                if bool(td["next", "done"].any()):
                    break
                td = step_mdp(td)
    finally:
        env.close()


def trace(method: str, scenario: str, seed: int, checkpoint: str, max_steps: int, loop_break: int | None = None) -> dict:
    """One episode, one env: the final TCP in the approach frame (cm), the phase, the tail's primitives; with
    ``loop_break`` (its ``revisits``) the actor runs under ``LoopBreak``."""
    make_policy = None
    if loop_break is not None:
        def make_policy(env):
            return LoopBreak(load_policy(method, env=env, checkpoint=checkpoint, seed=seed), revisits=loop_break)
    executed = []
    for _, nxt in rerun_steps(method, scenario, seed, checkpoint, max_steps, make_policy=make_policy):
        executed.append(PRIMITIVE_NAMES[int(nxt["shield", "action_index"].reshape(()))])
    tcp = nxt["arm", "ee_pos"].reshape(3).double().numpy()
    fruit = nxt["info", "fruit_pos"].reshape(3).double().numpy()
    h, lat, _ = approach_frame(fruit)
    rel = (tcp - fruit) * 100.0
    return {"steps": len(executed), "harvested": bool(nxt["info", "harvested"].reshape(())),
            "harmful": bool(nxt["info", "episode_collision"].reshape(())),
            "phase": PHASES[int(nxt["task", "phase"].reshape(()))], "along": float(rel @ h),
            "lateral": float(rel @ lat), "dz": float(rel[2]), "dist": float(np.linalg.norm(rel)),
            "kind": cycle_kind(executed[-TAIL:]), "top": Counter(executed[-TAIL:]).most_common(2)}


def planned_grasp_height(scenario: str, seed: int) -> float:
    """The grasp offset above the fruit centre (m) that the expert's first plan takes in this trial's scene."""
    env = make_orchard_env(scenario, seed=seed, render_camera=False)
    env.set_seed(seed)
    expert = PushAndGraspExpert(env, config=ExpertConfig(lookahead=False))  # the rule the analysed demos came from
    expert(env.reset())
    env.close()
    return round(float(expert.plan_info["candidate"]["e_final"]), 3)


def by_grasp_height(rows: list[dict]) -> None:
    table: Counter = Counter()
    for r in rows:
        table[(r["scenario"], planned_grasp_height(r["scenario"], int(r["seed"])), r["harvested"] == "True")] += 1
    print("| scenario | planned grasp offset (cm) | harvested | trials |")
    print("|---|---|---|---|")
    for scenario, height in sorted({(s, h) for s, h, _ in table}):
        n_ok, n_all = table[(scenario, height, True)], table[(scenario, height, True)] + table[(scenario, height, False)]
        print(f"| {scenario} | {height * 100:+.0f} | {n_ok} | {n_all} |")


def demo_reopens(folder: Path) -> None:
    td = read_buffer_folder(folder, "--demos")  # what BC reads: the stored rows of the collection, in RAM
    with open(folder / "episodes.csv") as f:
        scenario = {int(r["episode"]): r["scenario"] for r in csv.DictReader(f)}
    episode, action, phase = td["episode"], td["expert_index"].reshape(-1), td["task", "phase"].reshape(-1)
    counts: dict = {}
    for e in episode.unique().tolist():
        a = action[(episode == e) & (phase == PHASES.index("approach"))]
        starts = (a == PRIMITIVE_NAMES.index("open")) & torch.cat([torch.ones(1, dtype=torch.bool), a[:-1] != a[1:]])
        n = counts.setdefault(scenario[e], [0, 0])
        n[0] += int(starts.sum()) > 1
        n[1] += 1
    print("| scenario | demo episodes re-opening in the approach phase |")
    print("|---|---|")
    for s, (k, n) in counts.items():
        print(f"| {s} | {k}/{n} ({100 * k / n:.0f}%) |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--records", help="an evaluation's records.csv")
    p.add_argument("--demos", type=Path, help="a collect_expert.py folder: count its re-opens instead")
    p.add_argument("--method", default="bc")
    p.add_argument("--checkpoint", default=None, help="default: assets/checkpoints/<method>.pt")
    p.add_argument("--max-steps", type=int, default=600)
    p.add_argument("--loop-break", type=int, default=None, metavar="R",
                   help="rerun the failures under LoopBreak(revisits=R)")
    p.add_argument("--by-grasp-height", action="store_true", help="tabulate all trials by the expert's planned grasp offset")
    a = p.parse_args()
    torch.set_num_threads(1)
    if a.demos is not None:
        return demo_reopens(a.demos)
    if a.records is None:
        p.error("--records (or --demos) is required")
    ckpt = a.checkpoint or str(Path(__file__).resolve().parents[1] / "assets" / "checkpoints" / f"{a.method}.pt")
    with open(a.records) as f:
        rows = [r for r in csv.DictReader(f) if r["method"] == a.method]
    if a.by_grasp_height:
        return by_grasp_height(rows)
    rows = [r for r in rows if r["harvested"] != "True"]
    if not rows:
        raise SystemExit(f"{a.records}: no failed {a.method!r} trial")
    print("| scenario | seed | steps | phase | along / lateral / dz (cm) | dist (cm) | last 200 steps | kind |")
    print("|---|---|---|---|---|---|---|---|")
    kinds: Counter = Counter()
    for r in rows:
        t = trace(a.method, r["scenario"], int(r["seed"]), ckpt, a.max_steps, a.loop_break)
        rerun = "rerun unbatched" if a.loop_break is None else f"rerun under LoopBreak({a.loop_break})"
        kind = t["kind"] if not t["harvested"] else f"harvested when {rerun}" + (", harmful" if t["harmful"] else "")
        kinds[(t["phase"], kind)] += 1
        top = ", ".join(f"{n} {c}" for n, c in t["top"])
        print(f"| {r['scenario']} | {r['seed']} | {t['steps']} | {t['phase']} | {t['along']:.1f} / {t['lateral']:.1f} / "
              f"{t['dz']:.1f} | {t['dist']:.1f} | {top} | {kind} |", flush=True)
    print()
    for (phase, kind), n in sorted(kinds.items()):
        print(f"{n:3d}  {phase}: {kind}")


if __name__ == "__main__":
    main()
