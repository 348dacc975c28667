"""sha256 over every ``next`` key of 240 seeded random-action steps (rigid seed 3, multi_flexible seed 5).

A refactor that claims "same behaviour" must print the same hash as its base commit:
    git archive <base> pushavoid_trl | tar -x -C /tmp/base && PYTHONPATH=/tmp/base python benchmarks/trajectory_hash.py
    PYTHONPATH=$PWD python benchmarks/trajectory_hash.py
(~15-60 s of CPU.) Random actions rarely grasp: ``expert_trajectory_hash.py`` covers grasps and stem breaks.
"""
import hashlib
import numpy as np, torch
torch.set_num_threads(1)
from pushavoid_trl.envs.torchrl_env import make_orchard_env
h = hashlib.sha256()
for scen, seed in (("rigid", 3), ("multi_flexible", 5)):
    env = make_orchard_env(scen, seed=seed)
    td = env.reset()
    rng = np.random.RandomState(0)
    for t in range(120):
        td["action"] = torch.tensor(int(rng.randint(8)))
        td = env.step(td)
        nxt = td["next"]
        for k in sorted(nxt.keys(True, True), key=str):
            h.update(str(k).encode()); h.update(nxt[k].numpy().tobytes())
        td = nxt if not nxt["done"].any() else env.reset()
print(h.hexdigest())
