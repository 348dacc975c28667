"""Which harmful flag (info/rigid_contact or info/entrapment) rrt_connect_push raises, and in which stage first.

    python benchmarks/rrt_contact_kinds.py     # 3 paired scenes each of single_flexible and rigid
"""
import torch, numpy as np
torch.set_num_threads(1)
from torchrl.envs.utils import step_mdp
from pushavoid_trl.evaluation.methods import make_method_env, load_policy
from pushavoid_trl.evaluation.runner import paired_seed
for scen in ["single_flexible", "rigid"]:
  for t in range(3):
    env = make_method_env("rrt_connect_push", scen, paired_seed(0, scen, t))
    pol = load_policy("rrt_connect_push", env=env, checkpoint=None, seed=0)
    td = env.reset(); rc = en = 0; first = None
    for i in range(600):
        td = env.step(pol(td)); n = td["next"]
        r, e = bool(n["info","rigid_contact"].any()), bool(n["info","entrapment"].any())
        rc += r; en += e
        if (r or e) and first is None: first = (i, pol.stage, "rigid" if r else "entrap")
        if bool(n["info","harvested"].any()) or bool(n["done"].any()) or bool(td["planner","done"].any()): break
        td = step_mdp(td)
    print(scen, t, "rigid steps", rc, "entrap steps", en, "first", first, "harvested", bool(n["info","harvested"].any()), flush=True)
    env.close()
