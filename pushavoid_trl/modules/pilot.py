"""A scripted pilot with privileged geometry: straight to the fruit, grasp, carry to the bin.

It is not the paper's push-and-grasp expert; it proves that the world can be harvested, and it is the
policy of the smoke tests and of ``make run`` until trained checkpoints exist. It reads only the
tensordict (``info/fruit_pos`` is privileged and used by the pilot alone), so it runs as a TorchRL policy.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pushavoid_trl.envs.orchard.task import BIN_POS, GRASPING, PLACING
from pushavoid_trl.kinematics import CLOSE, OPEN

BIN_DROP = torch.tensor([BIN_POS[0], BIN_POS[1], BIN_POS[2] + 0.6], dtype=torch.float32)


def greedy_primitive(error: torch.Tensor) -> torch.Tensor:
    """Primitive (0..5) that reduces the largest component of ``error`` (target - tcp), shape (..., 3)."""
    axis = error.abs().argmax(-1)
    negative = torch.gather(error, -1, axis.unsqueeze(-1)).squeeze(-1) < 0
    return axis * 2 + negative.long()


class ScriptedPilot(TensorDictModuleBase):
    """Phase-driven waypoint follower: pre-grasp point, fruit, close, pull back, bin, open."""

    in_keys = [("arm", "ee_pos"), ("info", "fruit_pos"), ("task", "phase"), ("gripper", "state")]
    out_keys = ["action"]

    def __init__(self, pregrasp_standoff: float = 0.12, tol: float = 0.006, retreat_x: float = 0.62):
        super().__init__()
        self.pregrasp_standoff = pregrasp_standoff
        self.tol = tol
        self.retreat_x = retreat_x

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        tcp = td["arm", "ee_pos"].float()
        fruit = td["info", "fruit_pos"].float()
        phase = td["task", "phase"].squeeze(-1)
        closure = td["gripper", "state"].squeeze(-1)
        horiz = torch.nn.functional.pad(torch.nn.functional.normalize(fruit[..., :2], dim=-1), (0, 1))
        # approach along the horizontal ray from the base through the fruit: first to the pre-grasp point,
        # then in along the ray, correcting sideways drift back onto the ray before pushing on
        ahead = ((tcp - fruit) * -horiz).sum(-1, keepdim=True)  # distance in front of the fruit along the ray
        on_ray = fruit - horiz * ahead.clamp(min=0.0)
        drift = (on_ray - tcp).norm(dim=-1)
        far = ahead.squeeze(-1) > self.pregrasp_standoff + self.tol
        target = torch.where(far.unsqueeze(-1), fruit - horiz * self.pregrasp_standoff,
                             torch.where((drift > self.tol).unsqueeze(-1), on_ray, fruit))
        at_fruit = (fruit - tcp).norm(dim=-1) < 0.012
        action = greedy_primitive(target - tcp)
        action = torch.where(at_fruit, torch.full_like(action, CLOSE), action)
        # opened but not holding (released while on the stem) -> close again when at the fruit
        grasping = phase == GRASPING
        action = torch.where(grasping & at_fruit, torch.full_like(action, CLOSE), action)
        # placing: pull the fruit out towards the robot, then fly to the bin and open above it
        err_bin = BIN_DROP.to(tcp) - tcp
        place = greedy_primitive(err_bin)
        retreat = tcp[..., 0] > self.retreat_x
        place = torch.where(retreat, torch.ones_like(place), place)  # 1 = -x
        over_bin = err_bin.abs().amax(-1) < 0.02
        place = torch.where(over_bin, torch.full_like(place, OPEN), place)
        action = torch.where(phase == PLACING, place, action)
        # never carry on with closed fingers that hold nothing
        stray_closed = (closure > 0.5) & (phase < GRASPING) & ~at_fruit
        action = torch.where(stray_closed, torch.full_like(action, OPEN), action)
        td.set("action", action.long())
        return td
