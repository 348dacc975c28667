"""The ActionShield wired to the orchard arm: look-ahead by the env's own differential IK, capsules by its FK.

``ActionShield`` itself is generic; this module only supplies the two callables and the orchard's keys
(docs/interfaces.md): ``arm/joint_pos``, ``gripper/state``, ``arm/ee_pos``, ``arm/ee_quat``, ``task/phase``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from pushavoid_trl.kinematics import CLOSE, OPEN, STEP, ArmKinematics
from pushavoid_trl.transforms.shield import ActionShield

__all__ = ["ArmPrimitivePredictor", "ArmCapsuleModel", "make_orchard_shield"]


class ArmPrimitivePredictor:
    """``td -> (..., 8, H, 5)``: joint configuration (4) and gripper closure (1) after 1..H repeats of each primitive.

    The arm part is ``ArmKinematics.primitive_targets`` (the same damped-least-squares ``ik_step`` the env
    executes, one batched Jacobian call per look-ahead step for all 8 candidates). The motion primitives keep the
    current closure; ``open`` predicts the fully open gripper and ``close`` the fully closed one, so closing the
    fingers around a rigid branch is caught by the finger capsules.
    """

    def __init__(
        self,
        kin: ArmKinematics,
        horizon: int = 3,
        step: float = STEP,
        joint_key: NestedKey = ("arm", "joint_pos"),
        gripper_key: NestedKey = ("gripper", "state"),
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.kin, self.horizon, self.step = kin, int(horizon), float(step)
        self.joint_key, self.gripper_key = joint_key, gripper_key

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        q = td.get(self.joint_key).to(self.kin.dtype)
        closure = td.get(self.gripper_key).to(self.kin.dtype)
        if q.shape[-1] != 4 or closure.shape[-1] != 1:
            raise ValueError(f"expected {self.joint_key} (..., 4) and {self.gripper_key} (..., 1), "
                             f"got {tuple(q.shape)} and {tuple(closure.shape)}")
        qs = self.kin.primitive_targets(q, horizon=self.horizon, step=self.step)  # (..., 8, H, 4)
        c = closure[..., None, :].expand(*closure.shape[:-1], 8, 1).clone()
        c[..., OPEN, :] = 0.0
        c[..., CLOSE, :] = 1.0
        c = c.unsqueeze(-2).expand(*c.shape[:-1], self.horizon, 1)
        return torch.cat([qs, c], -1)


class ArmCapsuleModel:
    """``configs (..., 5) -> (a, b (..., 5, 3), radius (5,))``: the 3 fingers, palm and forearm of ArmKinematics."""

    def __init__(self, kin: ArmKinematics) -> None:
        self.kin = kin

    def __call__(self, configs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.kin.capsules(configs[..., :4], configs[..., 4])


def make_orchard_shield(
    kin: ArmKinematics | None = None, horizon: int = 3, cls: type[ActionShield] = ActionShield, **kwargs
) -> ActionShield:
    """An ``ActionShield`` for the orchard env (keys of docs/interfaces.md). ``kwargs`` go to ``ActionShield``.

    Defaults differ from the generic ones in one place: ``selection="swept"``, because the forearm capsule
    reaches 0.55 m behind the wrist, beyond any sensible radius around the end-effector.
    """
    kin = kin or ArmKinematics()
    opts = dict(
        ee_pos_key=("arm", "ee_pos"),
        ee_quat_key=("arm", "ee_quat"),
        phase_key=("task", "phase"),
        selection="swept",
        max_obstacles=256,
    )
    opts.update(kwargs)
    return cls(ArmPrimitivePredictor(kin, horizon=horizon), ArmCapsuleModel(kin), **opts)
