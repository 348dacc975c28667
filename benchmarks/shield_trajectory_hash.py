"""sha256 over every key (root and ``next``) of seeded shielded rollouts, for "same behaviour" refactors of the shield.

``benchmarks/trajectory_hash.py`` hashes the raw orchard env, which has no shield; this one runs the shield itself:
the toy point-robot scene in preference and index mode (paper cache, cache with break actions, no cache, disabled,
a batch of 2) and 40 steps of the full orchard pipeline (``make_env``, rigid seed 3, preference and index mode).
A refactor must print the same hash as its base commit:
    git archive <base> pushavoid_trl | tar -x -C /tmp/base && PYTHONPATH=/tmp/base python benchmarks/shield_trajectory_hash.py
    PYTHONPATH=$PWD python benchmarks/shield_trajectory_hash.py
(~1-2 min of CPU.) ``--toy`` skips the orchard part.
"""
import hashlib
import sys

import torch

torch.set_num_threads(1)
from torchrl.envs import ActionMask, Compose, TransformedEnv  # noqa: E402

from pushavoid_trl.testing import PointRobotCapsules, PointRobotGaussianEnv, PointRobotPredictor  # noqa: E402
from pushavoid_trl.transforms.shield import ActionShield  # noqa: E402

KEYS = dict(ee_pos_key=("robot", "ee_pos"), ee_quat_key=("robot", "ee_quat"), phase_key=("task", "phase"))


def digest(h, td) -> None:
    for k in sorted(td.keys(True, True), key=str):
        if any(str(p).startswith("_") for p in (k if isinstance(k, tuple) else (k,))):
            continue  # private entries are not part of the behaviour
        h.update(str(k).encode())
        h.update(td[k].contiguous().numpy().tobytes())


class Pref:
    def __init__(self, seed, index=False):
        self.gen, self.index = torch.Generator().manual_seed(seed), index

    def __call__(self, td):
        if self.index:
            td.set("action", torch.randint(0, 8, td.batch_size, generator=self.gen))
        else:
            # a share of +1/-1 vectors exercises the tie-break by margin
            p = torch.rand(*td.batch_size, 8, generator=self.gen) * 2 - 1
            if float(torch.rand((), generator=self.gen)) < 0.3:
                p = torch.where(p > 0.5, 1.0, -1.0)
            td.set("action", p)
        return td


def main() -> None:
    h = hashlib.sha256()
    toy = [
        ({}, {}, "preference"),
        ({"cache": False}, {}, "preference"),
        ({"cache_break_actions": (6, 7), "cache_margin": 0.01}, {"yaw_per_step_deg": 2.0}, "preference"),
        ({"enabled": False}, {}, "preference"),
        ({}, {"batch_size": (2,)}, "preference"),
        ({"selection": "swept", "max_obstacles": 16}, {}, "preference"),
        ({"action_mode": "index"}, {}, "index"),
        ({"action_mode": "index", "penalty": -0.5}, {"batch_size": (2,)}, "index"),
    ]
    for i, (skw, ekw, mode) in enumerate(toy):
        base = PointRobotGaussianEnv(map_seed=i, **ekw)
        shield = ActionShield(PointRobotPredictor(), PointRobotCapsules(0.02), **{**KEYS, **skw})
        env = TransformedEnv(base, Compose(shield, ActionMask()) if mode == "index" and skw.get("enabled", True)
                             else shield)
        env.set_seed(i)
        r = env.rollout(150, Pref(100 + i, index=mode == "index"), break_when_any_done=False)
        digest(h, r)
        print(i, mode, h.hexdigest()[:16], flush=True)
    if "--toy" not in sys.argv:
        from pushavoid_trl.pipeline import make_env

        for mode in ("preference", "index"):
            env = make_env("rigid", seed=3, action=mode, max_steps=600)
            env.set_seed(3)
            r = env.rollout(40, Pref(7, index=mode == "index"), break_when_any_done=False)
            digest(h, r)
            print("orchard", mode, h.hexdigest()[:16], flush=True)
    print(h.hexdigest())


if __name__ == "__main__":
    main()
