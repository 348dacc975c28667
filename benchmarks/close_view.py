"""What the eye-in-hand camera shows when an actor closes its open fingers, against whether that close catches a
branch: can the robot's own perception tell a close that will be a severe entrapment from a clean one?

For each trial (``runner.paired_seed(--seed, scenario, trial)``, one unbatched env per episode, seeded as
``orchard_episode`` seeds it), every step at which the shield executes ``close`` with the fingers open
(``gripper/state`` <= ``OPEN_CLOSURE``) after the first step is an event. Its label: a severe entrapment
(``info/severe_entrapment``) in the 25 steps that follow. Its features, from what the actor had when it chose the
close:

* ``gt``: the share of the camera's top ``--rows`` pixel rows that are flexible wood (the geom ids' class) within
  ``--near`` m (the ground truth a perfect segmenter would give);
* ``seg``: the same share with the pipeline's segmenter (``camera/sem_probs`` argmax: detector noise included),
  what an observation could carry;
* ``render``: the sum of the flexible channel of ``gaussian_obs`` (the 10 x 10 map render the actor reads today).

It prints, per feature, the ROC AUC of caught against clean closes (0.5: no information) and the closes it would
flag at the threshold that flags half of the caught ones.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/close_view.py --method bc --checkpoint assets/checkpoints/bc.pt
--scenarios single_flexible multi_flexible --trials 20``
"""
from __future__ import annotations

import argparse

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from pushavoid_trl.conventions.classes import FLEXIBLE
from pushavoid_trl.conventions.gripper import OPEN_CLOSURE
from pushavoid_trl.envs.torchrl_env import MAX_STEPS
from pushavoid_trl.evaluation.methods import checkpoint_env_options, load_policy, make_method_env
from pushavoid_trl.evaluation.runner import paired_seed
from pushavoid_trl.evaluation.seeding import seed_pipeline
from pushavoid_trl.kinematics import CLOSE

CAUGHT_WINDOW = 25  # steps after the close in which a severe entrapment counts as caused by it


def close_events(method: str, checkpoint: str | None, scenario: str, trial: int, seed: int, rows: int,
                 near: float) -> list[dict]:
    """The closes-with-open-fingers of one trial, with their features and labels."""
    s = paired_seed(seed, scenario, trial)
    env = make_method_env(method, scenario, s, **checkpoint_env_options(checkpoint))
    policy = load_policy(method, env=env, checkpoint=checkpoint, seed=s)
    classes = env.base_env.geom_classes
    seed_pipeline(env, s, scene=False)
    events, severe = [], []
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.reset()
            for t in range(MAX_STEPS):
                closure = float(td["gripper", "state"].reshape(()))
                depth = td["camera", "depth"][..., :rows, :]
                ids = td["camera", "segmentation"][..., :rows, :].long()
                gt = torch.where(ids >= 0, classes[ids.clamp(min=0)], torch.zeros_like(ids))
                sem = td["camera", "sem_probs"][..., :rows, :, :].argmax(-1)
                is_near = (depth > 0) & (depth < near)
                feats = {"gt": float((is_near & (gt == FLEXIBLE)).float().mean()),
                         "seg": float((is_near & (sem == FLEXIBLE)).float().mean()),
                         "render": float(td["gaussian_obs"][..., 2, :, :].sum())}
                td = env.step(policy(td))
                nxt = td["next"]
                prev = nxt["previous_primitive"].reshape(-1)
                severe.append(bool(nxt["info", "severe_entrapment"].any()))
                if t > 0 and prev.sum() > 0 and int(prev.argmax()) == CLOSE and closure <= OPEN_CLOSURE:
                    events.append({"t": t, **feats})
                if bool(nxt["done"].any()):
                    break
                td = step_mdp(td)
    finally:
        env.close()
    for e in events:
        e["caught"] = any(severe[e["t"]: e["t"] + CAUGHT_WINDOW])
        e.update(scenario=scenario, trial=trial)
    return events


def auc(pos: list[float], neg: list[float]) -> float:
    """P(a caught close scores above a clean one), ties counting half."""
    if not pos or not neg:
        return float("nan")
    return sum((p > n) + 0.5 * (p == n) for p in pos for n in neg) / (len(pos) * len(neg))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--method", default="bc")
    ap.add_argument("--checkpoint", default="assets/checkpoints/bc.pt", help="'none' for the expert")
    ap.add_argument("--scenarios", nargs="+", default=["single_flexible", "multi_flexible"])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1, help="evaluate.py's seed (1: the validation trials)")
    ap.add_argument("--rows", type=int, default=16, help="top pixel rows of the 40 looked at")
    ap.add_argument("--near", type=float, default=0.16, help="metres")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ckpt = None if args.checkpoint == "none" else args.checkpoint
    events = []
    for scenario in args.scenarios:
        for trial in range(args.trials):
            events += close_events(args.method, ckpt, scenario, trial, args.seed, args.rows, args.near)
    caught = [e for e in events if e["caught"]]
    clean = [e for e in events if not e["caught"]]
    print(f"{args.method} on {args.scenarios} x {args.trials} trials: {len(events)} closes with open fingers, "
          f"{len(caught)} caught a branch (severe entrapment within {CAUGHT_WINDOW} steps)")
    print("\n| feature | AUC caught vs clean | threshold flagging half the caught | clean closes flagged |")
    print("|---|---|---|---|")
    for k in ("gt", "seg", "render"):
        pos, neg = [e[k] for e in caught], [e[k] for e in clean]
        thr = sorted(pos)[len(pos) // 2] if pos else float("nan")
        flagged = sum(n >= thr for n in neg)
        print(f"| {k} | {auc(pos, neg):.3f} | {thr:.3f} | {flagged}/{len(neg)} |")


if __name__ == "__main__":
    main()
