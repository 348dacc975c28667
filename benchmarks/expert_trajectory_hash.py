"""sha256 over every ``next`` key of two expert episodes through the full pipeline (``single_flexible`` seed 1,
``rigid`` seed 2), each to its harvest: grasps, welds, stem breaks and releases, which the random actions of
``trajectory_hash.py`` and ``shield_trajectory_hash.py`` almost never reach.

A refactor of the task, the env or the pipeline that claims "same behaviour" must print the same hash as its base
commit (as in ``trajectory_hash.py``):
    git archive <base> pushavoid_trl | tar -x -C /tmp/base && PYTHONPATH=/tmp/base python benchmarks/expert_trajectory_hash.py
    PYTHONPATH=$PWD python benchmarks/expert_trajectory_hash.py
(~30 s of CPU.)
"""
import hashlib

import torch

import pushavoid_trl
from pushavoid_trl.modules.expert import PushAndGraspExpert

torch.set_num_threads(1)
h = hashlib.sha256()
for scenario, seed in (("single_flexible", 1), ("rigid", 2)):
    env = pushavoid_trl.make_env(scenario, seed=seed)
    expert = PushAndGraspExpert(env, action_key="expert_index", pref_key="action")
    td = env.rollout(600, expert, break_when_any_done=True)
    nxt = td["next"]
    for k in sorted(nxt.keys(True, True), key=str):
        h.update(str(k).encode())
        h.update(nxt[k].contiguous().numpy().tobytes())
    print(f"{scenario} seed {seed}: {td.shape[-1]} steps, harvested {bool(nxt['info', 'harvested'].any())}")
print(h.hexdigest())
