"""How often the shield overrides the expert on one scene, through the full pipeline: one ``PushAndGraspExpert``
episode (seeded as ``recipes/collect_expert.py`` seeds it), the primitive it asked for (``expert_index``) against
the one the shield executed (``shield/action_index``), and at the end the nearest rigid Gaussians of the map to the
tool point. Made for the pitched camera (``--camera-pitch``): a camera that maps more of a rigid branch near the
gripper makes the shield mask moves that the shipped camera's shield lets through (docs/agents.md, "Session 25").

Run: ``.venv/bin/python benchmarks/shield_overrides.py --scenario rigid --seed 758 --camera-pitch 30`` (~1 min).
"""
from __future__ import annotations

import argparse

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

import pushavoid_trl
from pushavoid_trl.evaluation.seeding import seed_pipeline
from pushavoid_trl.modules.expert import PushAndGraspExpert
from pushavoid_trl.conventions import classes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="rigid")
    ap.add_argument("--seed", type=int, default=758)
    ap.add_argument("--camera-pitch", type=float, default=0.0)
    ap.add_argument("--max-steps", type=int, default=600)
    args = ap.parse_args()
    torch.set_num_threads(1)
    env = pushavoid_trl.make_env(args.scenario, seed=args.seed, camera_pitch_deg=args.camera_pitch,
                                 max_steps=args.max_steps)
    env.base_env.seed_scene(args.seed)
    seed_pipeline(env, args.seed, scene=False)
    expert = PushAndGraspExpert(env, action_key="expert_index", pref_key="action")
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        r = env.rollout(args.max_steps, expert, break_when_any_done=True)
    wanted, done = r["expert_index"].reshape(-1), r["next", "shield", "action_index"].reshape(-1)
    over = (wanted != done).nonzero().reshape(-1)
    print(f"{args.scenario} seed {args.seed}, camera pitch {args.camera_pitch:g} deg: {r.shape[0]} steps, harvested "
          f"{bool(r['next', 'info', 'harvested'][-1])}, the shield overrode {over.numel()} of the expert's steps"
          + (f" (first at step {int(over[0])})" if over.numel() else ""))
    if over.numel():
        k = int(over[0])
        mask, margin = r[k]["action_mask"].int().tolist(), [round(m, 2) for m in r[k]["shield", "margin"].tolist()]
        print(f"  at step {k}: asked for primitive {int(wanted[k])}, got {int(done[k])}; mask {mask}, margins {margin}")
    last = r[-1]["next"]
    g = last["gaussians"]
    valid = g["valid"]
    rigid = g["sem"][valid].argmax(-1) == classes.RIGID
    rel = g["mean"][valid][rigid] - last["arm", "ee_pos"]
    near = rel.norm(dim=-1).argsort()[:5]
    print(f"  at the end: {int(rigid.sum())} rigid Gaussians of {int(valid.sum())}; the nearest to the tool point "
          f"(cm, world x/y/z): {[[round(float(v) * 100, 1) for v in rel[i]] for i in near]}")
    env.close()


if __name__ == "__main__":
    main()
