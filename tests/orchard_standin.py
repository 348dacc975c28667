"""A stand-in front end for the real orchard env, until perception and the shield land.

The orchard env (``pushavoid_trl.envs.make_orchard_env``) gives raw observables and a
``Categorical(8)`` action. This adapter lets ``recipes/train.py`` drive it anyway:

* ``observation`` is the 16 proprioceptive numbers, not the 425-d semantic state;
* a continuous action is a preference vector executed by its argmax, with no mask, like the
  unshielded td3/ddpg/sac baselines.

It only shows that the recipe, the buffers (which must drop ``camera/*`` and ``info/*``) and the
checkpoints work on the MuJoCo env. It is not the pipeline. Replace it with the real factory.
"""

from __future__ import annotations

from typing import Any

import torch
from torchrl.data import Bounded, Composite
from torchrl.envs import CatTensors, Compose, EnvBase, Transform, TransformedEnv

PROPRIO = [("arm", "joint_pos"), ("arm", "joint_vel"), ("arm", "ee_pos"), ("arm", "ee_quat"), ("gripper", "state")]


class PreferenceArgmax(Transform):
    """Outer action: a preference vector in [-1, 1]^8. Inner action: its argmax, a primitive index."""

    def __init__(self, n: int = 8) -> None:
        super().__init__(in_keys_inv=["action"], out_keys_inv=["action"])
        self.n = n

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        return action.argmax(-1)

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        device = input_spec.device
        input_spec["full_action_spec", "action"] = Bounded(-1.0, 1.0, (self.n,), device=device)
        return input_spec


def make_orchard_standin_env(cfg: Any) -> EnvBase:
    """Env factory (the recipe's contract): the real orchard env behind the stand-in front end."""
    from pushavoid_trl.envs import make_orchard_env

    env = make_orchard_env(
        scenario=str(cfg["scenario"]), seed=int(cfg["seed"]), max_steps=int(cfg["max_steps"]),
        **dict(cfg.get("kwargs", {}) or {}),
    )
    transforms = [CatTensors(in_keys=PROPRIO, out_key="observation", del_keys=False)]
    if cfg.get("action_space", "continuous") == "continuous":
        transforms.append(PreferenceArgmax())
    return TransformedEnv(env, Compose(*transforms))
