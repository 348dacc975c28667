"""Episode returns of idle / random / pilot / expert per scenario on the bare env, under the default reward.

Checks the two properties the reward must have (docs/learning_signal.md): every harvested expert episode returns
more than every non-harvested episode of idle, random and the straight-in pilot, and the mean expert return is
at least 50 above idle's. Every episode is one seed (``env.set_seed(seed)``, at most 600 steps); random draws
from ``RandomPolicy(seed=seed)``. ``--dump FILE`` appends one JSON line per episode with the per-step reward
terms and danger flags, so that other coefficients can be evaluated offline (:func:`replay_return`).

Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/returns.py [--seeds 10] [--scenarios ...] [--dump f.jsonl]``
and, for the table over chunks of scenarios, ``--table f.jsonl`` (no simulation: reads the dumped episodes).
"""
from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Iterable

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.envs.orchard.scenarios import SCENARIOS
from pushavoid_trl.envs.orchard.task import RewardConfig
from pushavoid_trl.kinematics import OPEN
from pushavoid_trl.modules.expert import PushAndGraspExpert
from pushavoid_trl.modules.pilot import ScriptedPilot
from pushavoid_trl.modules.random_policy import RandomPolicy

POLICIES = ("idle", "random", "pilot", "expert")


class IdlePolicy(TensorDictModuleBase):
    """Always primitive 6 ('open'): the arm stays at the observation pose. The do-nothing baseline."""

    in_keys: list = []
    out_keys = ["action"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td.set("action", torch.full(td.batch_size, OPEN, dtype=torch.int64))
        return td


def make_policy(name: str, env, seed: int):
    if name == "idle":
        return IdlePolicy()
    if name == "random":
        return RandomPolicy(seed=seed)
    if name == "pilot":
        return ScriptedPilot()
    if name == "expert":
        return PushAndGraspExpert(env)
    raise ValueError(f"unknown policy {name!r}; expected one of {POLICIES}")


def run_episode(env, policy, seed: int, max_steps: int = 600) -> dict:
    """One seeded episode: its return and, per step, the reward terms and the danger flags."""
    env.set_seed(seed)
    td = env.reset()
    terms: dict[str, list[float]] = {}
    flags: dict[str, list[int]] = {"entrapment": [], "severe_entrapment": [], "rigid_contact": []}
    ret = 0.0
    with torch.no_grad():
        for _ in range(max_steps):
            td = env.step(policy(td))
            nxt = td["next"]
            ret += float(nxt["reward"])
            for k, v in env.task.reward_terms.items():
                terms.setdefault(k, []).append(float(v))
            for k in flags:
                flags[k].append(int(nxt["info", k]))
            if bool(nxt["done"]):
                break
            td = nxt
    return {"return": ret, "harvested": bool(nxt["info", "harvested"]), "grasped": bool(nxt["info", "grasped"]),
            "steps": len(flags["entrapment"]), "terms": terms, **flags}


def replay_return(ep: dict, old: RewardConfig, new: RewardConfig, per_step: float | None = None) -> float:
    """The return an episode recorded under ``old`` would have had under ``new`` (same trajectory: no policy
    here reads the reward). ``per_step`` replaces the danger charge by that much per step in danger (the old,
    literal reading of sigma_danger, which ``RewardConfig`` no longer expresses)."""
    t = ep["terms"]
    n = len(t["r_time"])
    scale = lambda k, a, b: np.asarray(t[k]) * (b / a if a else 0.0)  # noqa: E731
    total = (scale("r_g", old.k_g, new.k_g).sum() + scale("r_p", old.k_p, new.k_p).sum()
             + scale("r_place", old.k_t, new.k_t).sum() + scale("r_sc", old.k_sc, new.k_sc).sum()
             - new.gamma_t * n * (n + 1) / 2)
    charged, prev = 0.0, False
    for e, r in zip(ep["entrapment"], ep["rigid_contact"]):
        d = bool(e or r)
        c = (per_step * d) if per_step is not None else new.danger(d, prev, charged)
        charged += c
        prev = d
    return float(total - charged)


# the danger charges compared in docs/learning_signal.md (same trajectories, returns replayed)
CANDIDATES = {
    "5 per step (the old charge)": (RewardConfig(), 5.0),
    "onset 5 + 0.25/step, no cap": (RewardConfig(danger_cap=math.inf), None),
    "onset 5 + 0.25/step, cap 20 (default)": (RewardConfig(), None),
    "onset 5 + 1/step, cap 20": (RewardConfig(danger_step=1.0), None),
    "onset 5 + 0.25/step, cap 40": (RewardConfig(danger_cap=40.0), None),
}


def compare(episodes: Iterable[dict], recorded: RewardConfig) -> str:
    """Replay every dumped episode under each candidate danger charge and check the two properties."""
    eps = list(episodes)
    worst = max((abs(replay_return(e, recorded, recorded) - e["return"]) for e in eps), default=0.0)
    if worst > 1e-3:  # the replay must reproduce the recorded returns before it says anything about others
        raise ValueError(f"replay differs from the recorded returns by {worst:.4f}: dump not from {recorded}")
    lines = ["| danger charge | expert mean | min harvested expert | max non-harvested idle/random/pilot | "
             "expert - idle | mean harvested pilot |", "|---|---|---|---|---|---|"]
    for name, (cfg, per_step) in CANDIDATES.items():
        r = {id(e): replay_return(e, recorded, cfg, per_step) for e in eps}
        ex = [r[id(e)] for e in eps if e["policy"] == "expert"]
        hx = [r[id(e)] for e in eps if e["policy"] == "expert" and e["harvested"]]
        other = [r[id(e)] for e in eps if e["policy"] != "expert" and not e["harvested"]]
        idle = [r[id(e)] for e in eps if e["policy"] == "idle"]
        hp = [r[id(e)] for e in eps if e["policy"] == "pilot" and e["harvested"]]
        f = lambda xs, fn: f"{fn(xs):.1f}" if xs else "-"  # noqa: E731
        lines.append(f"| {name} | {f(ex, np.mean)} | {f(hx, min)} | {f(other, max)} | "
                     f"{np.mean(ex) - np.mean(idle):.1f} | {f(hp, np.mean)} |")
    return "\n".join(lines)


def table(episodes: Iterable[dict]) -> str:
    eps = list(episodes)
    lines = ["| scenario | policy | n | harvested | mean | min | max | entrapment steps | severe steps |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in SCENARIOS:
        for p in POLICIES:
            rows = [e for e in eps if e["scenario"] == s and e["policy"] == p]
            if not rows:
                continue
            r = np.array([e["return"] for e in rows])
            lines.append(f"| {s} | {p} | {len(rows)} | {sum(e['harvested'] for e in rows)} | {r.mean():.1f} | "
                         f"{r.min():.1f} | {r.max():.1f} | {np.mean([sum(e['entrapment']) for e in rows]):.1f} | "
                         f"{np.mean([sum(e['severe_entrapment']) for e in rows]):.1f} |")
    harvested_expert = [e["return"] for e in eps if e["policy"] == "expert" and e["harvested"]]
    others = [e["return"] for e in eps if e["policy"] != "expert" and not e["harvested"]]
    mean = lambda p: float(np.mean([e["return"] for e in eps if e["policy"] == p]))  # noqa: E731
    lines.append("")
    if harvested_expert and others:
        lines.append(f"min harvested-expert return {min(harvested_expert):.1f} vs max non-harvested "
                     f"idle/random/pilot return {max(others):.1f}: "
                     f"{'PASS' if min(harvested_expert) > max(others) else 'FAIL'}")
    if any(e["policy"] == "expert" for e in eps) and any(e["policy"] == "idle" for e in eps):
        gap = mean("expert") - mean("idle")
        lines.append(f"mean expert - mean idle = {gap:.1f} (target >= 50): {'PASS' if gap >= 50 else 'FAIL'}")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    ap.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    ap.add_argument("--dump", help="append one JSON line per episode to this file")
    ap.add_argument("--table", help="print the table of a dump file and exit (no simulation)")
    ap.add_argument("--compare", action="store_true",
                    help="with --table: also replay the dumped episodes under the candidate danger charges")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.table:
        with open(args.table) as f:
            eps = [json.loads(line) for line in f if line.strip()]
        print(table(eps))
        if args.compare:  # the dump was recorded under the default RewardConfig
            print("\n" + compare(eps, RewardConfig()))
        return
    episodes = []
    t0 = time.perf_counter()
    for s in args.scenarios:
        env = make_orchard_env(s, seed=0)
        for p in args.policies:
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                ep = {"scenario": s, "policy": p, "seed": seed, **run_episode(env, make_policy(p, env, seed), seed)}
                episodes.append(ep)
                print(f"{s} {p} seed={seed} return={ep['return']:.1f} harvested={ep['harvested']} "
                      f"entrap={sum(ep['entrapment'])} severe={sum(ep['severe_entrapment'])} "
                      f"rigid={sum(ep['rigid_contact'])}", flush=True)
                if args.dump:
                    with open(args.dump, "a") as f:
                        f.write(json.dumps(ep) + "\n")
        env.close()
    print(f"\n{len(episodes)} episodes, {time.perf_counter() - t0:.0f} s, reward {RewardConfig()}\n")
    print(table(episodes))


if __name__ == "__main__":
    main()
