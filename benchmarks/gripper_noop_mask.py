"""A shielded actor with and without ``GripperNoOpMask``, on the training-time held-out seeds.

Runs ``--checkpoint`` (a shielded, preference-action actor: bc, ae_td3) deterministically on ``--episodes``
held-out ``--scenario`` seeds (``--seed + 1000003 + i``, what ``recipes/train.py``'s eval uses, the scene and the
perception noise reseeded by ``seed_pipeline``), once with the mask (``make_env(mask_gripper_noops=True)``, the
default) and once without, and prints per condition: harvests, harmful collisions, mean length, and the longest
run of one gripper primitive executed in a row (the no-op fixed point the mask breaks).

``--demos FOLDER`` instead replays the default ``GripperNoOpMask`` over a ``recipes/collect_expert.py`` folder (full
pipeline: stored closures and executed primitives) and counts, per episode, the largest stall count its counter
reaches for 'open' and for 'close': at or below ``open_patience`` / ``patience``, the mask removes nothing the
expert does.

Run: ``MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python benchmarks/gripper_noop_mask.py
--checkpoint assets/checkpoints/bc.pt --episodes 10``, or ``... --demos data/expert/s17/lab320``
"""
from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

import pushavoid_trl
from pushavoid_trl.evaluation.methods import checkpoint_env_options, load_actor
from pushavoid_trl.evaluation.seeding import seed_pipeline
from pushavoid_trl.kinematics import CLOSE, OPEN
from pushavoid_trl.transforms.gripper_mask import GripperNoOpMask
from pushavoid_trl.transforms.perception import PROPRIO_SLOTS

HELD_OUT = 1000003  # recipes/conf/config.yaml eval.seed_offset


def longest_gripper_run(index: torch.Tensor) -> int:
    best = run = 0
    prev = None
    for a in index.reshape(-1).tolist():
        run = run + 1 if a == prev and a >= OPEN else (1 if a >= OPEN else 0)
        best, prev = max(best, run), a
    return best


def largest_stall_counts(folder: Path, mask: GripperNoOpMask) -> dict[int, Counter]:
    """{OPEN: Counter(count -> episodes), CLOSE: ...}: per demo episode, the largest stall count that ``mask``'s own
    counter (``shield/gripper_stall``) reaches, replayed over the stored closures and executed primitives. A
    command is masked once its count is at ``patience`` before it runs, so a largest count at or below it means
    the mask removed nothing the expert did."""
    from tensordict import TensorDict

    from pushavoid_trl.algorithms.ae_td3 import read_buffer_folder

    td = read_buffer_folder(folder, "--demos")
    grip = 400 + PROPRIO_SLOTS["gripper"].start  # observation = gaussian_obs (400) + proprio (docs/interfaces.md)
    executed = torch.where(td["action_mask"], td["action"], torch.full_like(td["action"], -torch.inf)).argmax(-1)
    closure, closure_next = td["observation"][:, grip:grip + 1], td["next", "observation"][:, grip:grip + 1]
    episode = td["episode"].reshape(-1)
    feasible = torch.ones(1, 8, dtype=torch.bool)
    out: dict[int, Counter] = {OPEN: Counter(), CLOSE: Counter()}
    for e in episode.unique().tolist():
        rows = (episode == e).nonzero().reshape(-1).tolist()  # an episode's rows are stored whole, in step order
        prev = mask._reset(None, TensorDict({("gripper", "state"): closure[rows[0]][None], "action_mask": feasible},
                                            batch_size=[1]))
        best = torch.zeros(2)
        for t in rows:
            prev = mask._step(prev, TensorDict({("gripper", "state"): closure_next[t][None], "action_mask": feasible,
                                                ("shield", "action_index"): executed[t].reshape(1, 1)}, batch_size=[1]))
            best = torch.maximum(best, prev["shield", "gripper_stall"][0, :2])
        out[OPEN][int(best[0])] += 1
        out[CLOSE][int(best[1])] += 1
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="assets/checkpoints/bc.pt")
    p.add_argument("--scenario", default="random")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=600)
    p.add_argument("--demos", type=Path, help="a collect_expert.py folder: count the expert's stalled commands instead")
    a = p.parse_args()
    torch.set_num_threads(1)
    if a.demos is not None:
        mask = GripperNoOpMask()
        counts = largest_stall_counts(a.demos, mask)
        print(f"{a.demos}: per episode, the largest stall count of {mask!r} over the expert's steps")
        print("| command | episodes (largest count: episodes) | largest | patience |")
        print("|---|---|---|---|")
        for cmd, name, patience in ((OPEN, "open", mask.open_patience), (CLOSE, "close", mask.patience)):
            hist = ", ".join(f"{k}: {v}" for k, v in sorted(counts[cmd].items()))
            print(f"| {name} | {hist} | {max(counts[cmd])} | {patience} |")
        return
    from env_step import cpu_name  # benchmarks/ is the script's folder, so on sys.path

    print(f"{a.checkpoint} on {a.episodes} held-out {a.scenario} seeds, CPU: {cpu_name()}")
    print("| no-op mask | harvested | harmful collision | mean length | longest gripper run (median, max) |")
    print("|---|---|---|---|---|")
    for on in (True, False):
        env = pushavoid_trl.make_env(a.scenario, seed=a.seed, max_steps=a.max_steps, mask_gripper_noops=on,
                                     **checkpoint_env_options(a.checkpoint))
        actor, _ = load_actor(a.checkpoint, env)
        harvested, collided, lengths, runs = 0, 0, [], []
        for i in range(a.episodes):
            seed_pipeline(env, a.seed + HELD_OUT + i)
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                r = env.rollout(a.max_steps, actor, break_when_any_done=True)
            harvested += bool(r["next", "info", "harvested"][-1])
            collided += bool(r["next", "info", "harmful_collision"].any())
            lengths.append(r.shape[0])
            runs.append(longest_gripper_run(r["next", "shield", "action_index"]))
        env.close()
        runs_t = torch.tensor(runs, dtype=torch.float32)
        print(f"| {'on' if on else 'off'} | {harvested}/{a.episodes} | {collided}/{a.episodes} | "
              f"{sum(lengths) / len(lengths):.0f} | {runs_t.median().item():.0f}, {int(runs_t.max())} |", flush=True)


if __name__ == "__main__":
    main()
