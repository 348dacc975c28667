"""A shielded actor with and without ``GripperNoOpMask``, on the training-time held-out seeds.

Runs ``--checkpoint`` (a shielded, preference-action actor: bc, ae_td3) deterministically on ``--episodes``
held-out ``--scenario`` seeds (``--seed + 1000003 + i``, what ``recipes/train.py``'s eval uses, the scene and the
perception noise reseeded by ``seed_pipeline``), once with the mask (``make_env(mask_gripper_noops=True)``, the
default) and once without, and prints per condition: harvests, harmful collisions, mean length, and the longest
run of one gripper primitive executed in a row (the no-op fixed point the mask breaks).

``--demos FOLDER`` instead counts, in a ``recipes/collect_expert.py`` folder (full pipeline), the runs of 'open' and
of 'close' that the expert executed in a row without moving the fingers (the closure within ``stall_tol`` of where
the run began, the transform's own rule): the longest is the least ``patience`` / ``open_patience`` that masks
nothing the expert does.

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
from pushavoid_trl.transforms.perception import PROPRIO_SLOTS

HELD_OUT = 1000003  # recipes/conf/config.yaml eval.seed_offset


def longest_gripper_run(index: torch.Tensor) -> int:
    best = run = 0
    prev = None
    for a in index.reshape(-1).tolist():
        run = run + 1 if a == prev and a >= OPEN else (1 if a >= OPEN else 0)
        best, prev = max(best, run), a
    return best


def stalled_runs(folder: Path, stall_tol: float = 0.01) -> dict[int, Counter]:
    """{OPEN: Counter(run length -> runs), CLOSE: ...}: the expert's executed gripper commands that moved nothing."""
    from pushavoid_trl.algorithms.ae_td3 import read_buffer_folder

    td = read_buffer_folder(folder, "--demos")
    grip = 400 + PROPRIO_SLOTS["gripper"].start  # observation = gaussian_obs (400) + proprio (docs/interfaces.md)
    executed = torch.where(td["action_mask"], td["action"], torch.full_like(td["action"], -torch.inf)).argmax(-1)
    closure, closure_next = td["observation"][:, grip].tolist(), td["next", "observation"][:, grip].tolist()
    episode = td["episode"].reshape(-1).tolist()
    runs: dict[int, Counter] = {OPEN: Counter(), CLOSE: Counter()}
    for cmd in (OPEN, CLOSE):
        count, ref = 0, None
        for t, a in enumerate(executed.tolist()):
            if t and episode[t] != episode[t - 1] or a != cmd:  # a new episode or another primitive ends a run
                if count:
                    runs[cmd][count] += 1
                count, ref = 0, None
            if a != cmd:
                continue
            ref = closure[t] if ref is None else ref
            if abs(closure_next[t] - ref) < stall_tol:
                count += 1
            else:  # the fingers moved: the run starts again from here
                if count:
                    runs[cmd][count] += 1
                count, ref = 0, closure_next[t]
        if count:
            runs[cmd][count] += 1
    return runs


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
        runs = stalled_runs(a.demos)
        print(f"{a.demos}: runs of one gripper command executed without moving the fingers")
        print("| command | runs (length: count) | longest |")
        print("|---|---|---|")
        for cmd, name in ((OPEN, "open"), (CLOSE, "close")):
            hist = ", ".join(f"{k}: {v}" for k, v in sorted(runs[cmd].items())) or "none"
            print(f"| {name} | {hist} | {max(runs[cmd], default=0)} |")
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
