"""Do scripted wrappers around the grasp make the committed actor's harvests cleaner?

``evaluate`` plays the evaluator's validation trials (``paired_seed(seed, scenario, trial)``, as
``recipes/evaluate.py seed=S trials=T`` plays them), batched through the evaluator's ``episode_queue``, with the
actor alone (``--wrapper none``: the control arm) or wrapped (docs/agents.md, "Session 35"):

- ``retrace``: ``RetraceAfterGrasp``, back out along the loop-erased approach once the fruit is held
  (``--max-moves``: how far; 0, the default, the whole path);
- ``low_grasp``: ``LowGrasp``, lower the open gripper by whole steps until it is ``--below`` under the perceived
  fruit centre before the first close.

It writes one JSON line per trial, with the steps of the first grasp and of the first harmful collision and the
TCP's offset from the fruit's centre at that grasp (privileged, a metric only). ``heights`` tabulates the harmful
share by that grasp height; ``compare`` tabulates a control file against a treated one on the same trials (harm_critic.py's table: harvests,
harmful share, clean harvests and time, with z-tests).

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/policy_wrappers.py evaluate --seed 1 --out w/control_s1.jsonl``;
``evaluate --wrapper low_grasp --seed 1 --out w/low_s1.jsonl``; ``compare --control w/control_s1.jsonl --treated
w/low_s1.jsonl``.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch
from tensordict import TensorDictBase

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/: its sibling harm_critic.py
from harm_critic import LAB, METHOD, compare  # noqa: E402

from pushavoid_trl.evaluation.methods import checkpoint_env_options, load_policy, make_method_env  # noqa: E402
from pushavoid_trl.evaluation.metrics import record_from_rollout  # noqa: E402
from pushavoid_trl.evaluation.runner import LOCALIZED_KEY, episode_queue, kept_step, paired_seed  # noqa: E402
from pushavoid_trl.modules.expert import approach_frame  # noqa: E402
from pushavoid_trl.modules.low_grasp import LowGrasp  # noqa: E402
from pushavoid_trl.modules.retrace import RetraceAfterGrasp  # noqa: E402

WRAPPERS = ("none", "retrace", "low_grasp")


def _first(flag: torch.Tensor) -> int | None:
    """The first step at which ``flag`` (steps, 1) is true, or None."""
    hits = flag.reshape(-1).nonzero()
    return int(hits[0]) if len(hits) else None


def wrap(policy, wrapper: str, max_moves: int, below: float):
    """``policy`` under ``wrapper`` (``WRAPPERS``)."""
    if wrapper == "retrace":
        return RetraceAfterGrasp(policy, max_moves=max_moves or None)
    if wrapper == "low_grasp":
        return LowGrasp(policy, below=below)
    return policy


def _counts(policy) -> dict:
    """What a wrapper counted: its scripted steps, and the moves the shield masked."""
    if isinstance(policy, RetraceAfterGrasp):
        return {"scripted": policy.retrace_steps, "skipped": policy.skipped}
    if isinstance(policy, LowGrasp):
        return {"scripted": policy.lowering_steps, "gated": policy.gated}
    return {}


def keep(td: TensorDictBase) -> TensorDictBase:
    """What a step keeps: the evaluator's (``kept_step``) and the TCP position."""
    kept = kept_step(td["next"])
    kept["ee_pos"] = td["next", "arm", "ee_pos"].reshape(*td.batch_size, 3)
    return kept


def grasp_offset_mm(steps: TensorDictBase) -> list[float] | None:
    """The TCP's offset from the fruit's centre at the first grasped step, in the fruit's approach frame (along the
    approach axis, sideways, up; mm), or None without a grasp. Privileged (``info/fruit_pos``): a metric only."""
    t = _first(steps["next", "info", "grasped"])
    if t is None:
        return None
    fruit = steps["next", "info", "fruit_pos"][t].reshape(3).double().numpy()
    offset = steps["ee_pos"][t].reshape(3).double().numpy() - fruit
    return [round(1e3 * float(offset @ axis), 2) for axis in approach_frame(fruit)]


def heights(files: list[Path]) -> None:
    """Harmful share of harvests by the grasp's height over the fruit's centre, in bins of one primitive step."""
    rows = [json.loads(line) for p in files for line in p.read_text().splitlines()]
    rows = [r for r in rows if r["harvested"] and r.get("grasp_offset_mm")]
    print(f"{len(rows)} harvests with a grasp ({', '.join(str(p) for p in files)})\n")
    print("| TCP height over the fruit's centre at the grasp | harvests | harmful | share |")
    print("|---|---|---|---|")
    for lo, hi in [(-math.inf, -15), (-15, -5), (-5, 5), (5, 15), (15, math.inf)]:
        b = [r for r in rows if lo <= r["grasp_offset_mm"][2] < hi]
        x = sum(r["harmful"] for r in b)
        print(f"| [{lo:g}, {hi:g}) mm | {len(b)} | {x} | {x / len(b) if b else float('nan'):.0%} |")


def evaluate(checkpoint: str, wrapper: str, max_moves: int, below: float, seed: int, trials: int, num_envs: int,
             out: Path, scenarios: list[str]) -> None:
    """The arm's records on the validation trials of ``scenarios``."""
    rows = []
    out.parent.mkdir(parents=True, exist_ok=True)
    counts: dict[str, int] = {}
    with out.open("w") as f:
        for scenario in scenarios:
            env = make_method_env(METHOD, scenario, 0, num_envs=num_envs, **checkpoint_env_options(checkpoint))
            policy = load_policy(METHOD, env=env, checkpoint=checkpoint)
            policy = wrap(policy, wrapper, max_moves, below)
            seeds = [paired_seed(seed, scenario, t) for t in range(trials)]
            try:
                for k, steps in episode_queue(env, policy, seeds, [600] * trials, keep):
                    r = record_from_rollout(steps, method=METHOD, scenario=scenario, seed=seeds[k],
                                            localized_key=LOCALIZED_KEY)
                    info = steps["next", "info"]
                    rows.append(dict(scenario=scenario, trial=k, seed=seeds[k], harvested=r.harvested,
                                     harmful=r.harmful_collision, time_s=r.time_s, steps=r.steps,
                                     first_grasp_step=_first(info["grasped"]),
                                     first_harm_step=_first(info["harmful_collision"]),
                                     grasp_offset_mm=grasp_offset_mm(steps), wrapper=wrapper))
                    f.write(json.dumps(rows[-1]) + "\n")
                    f.flush()
            finally:
                env.close()
            for key, v in _counts(policy).items():
                counts[key] = counts.get(key, 0) + v
    h = [r for r in rows if r["harvested"]]
    print(f"{out}: {len(h)}/{len(rows)} harvests, {sum(r['harmful'] for r in h)} harmful, time "
          f"{sum(r['time_s'] for r in rows) / len(rows):.2f} s, {wrapper} {counts}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("evaluate")
    e.add_argument("--checkpoint", default="assets/checkpoints/ae_td3.pt")
    e.add_argument("--wrapper", choices=WRAPPERS, default="none", help="none: the control arm")
    e.add_argument("--max-moves", type=int, default=0, help="retrace: how many moves back; 0: the whole path")
    e.add_argument("--below", type=float, default=0.005, help="low_grasp: close this far (m) under the centre")
    e.add_argument("--seed", type=int, default=1)
    e.add_argument("--trials", type=int, default=20, help="per lab scenario")
    e.add_argument("--num-envs", type=int, default=10)
    e.add_argument("--scenarios", nargs="+", default=list(LAB), choices=LAB)
    e.add_argument("--out", type=Path, required=True)
    g = sub.add_parser("heights")
    g.add_argument("files", type=Path, nargs="+")
    c = sub.add_parser("compare")
    c.add_argument("--control", type=Path, nargs="+", required=True)
    c.add_argument("--treated", type=Path, nargs="+", required=True)
    c.add_argument("--method", default=METHOD, help="the rows of an evaluator's records.csv to compare")
    c.add_argument("--treated-method", default=None, help="the treated files' method, if not --method's")
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.cmd == "compare":
        compare(a.control, a.treated, label="treated", method=a.method, treated_method=a.treated_method)
        return
    if a.cmd == "heights":
        heights(a.files)
        return
    if a.max_moves < 0:
        sys.exit(f"--max-moves must be >= 0 (0: the whole path), got {a.max_moves}")
    evaluate(a.checkpoint, a.wrapper, a.max_moves, a.below, a.seed, a.trials, a.num_envs, a.out, a.scenarios)


if __name__ == "__main__":
    main()
