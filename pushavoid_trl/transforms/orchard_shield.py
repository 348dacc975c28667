"""The shield wired to the orchard arm: look-ahead by the env's own differential IK, capsules by its FK.

The shield itself (``make_shield`` / ``ActionShield``: ``Compose(ShieldMask, MaskedArgmax, OverridePenalty)``) is
generic; this module only supplies the two callables and the orchard's keys
(docs/interfaces.md): ``arm/joint_pos``, ``gripper/state``, ``arm/ee_pos``, ``arm/ee_quat``, ``task/phase``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from pushavoid_trl.envs.torchrl_env import orchard_base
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
    """``configs (..., 5) -> (a, b (..., 5, 3), radius (5,))``: the 3 fingers, palm and forearm of ArmKinematics.

    ``pad`` (m) grows every radius: a clearance for the perceived map's error (its Gaussians' envelope can fall
    short of the real branch surface by a millimetre or so), kept whatever the cache has used up.
    """

    def __init__(self, kin: ArmKinematics, pad: float = 0.0) -> None:
        if not pad >= 0:
            raise ValueError(f"capsule pad must be >= 0 m, got {pad}")
        self.kin, self.pad = kin, float(pad)

    def __call__(self, configs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        a, b, r = self.kin.capsules(configs[..., :4], configs[..., 4])
        return a, b, r + self.pad


ORCHARD_CACHE_MARGIN = 0.003  # m: capsule inflation = the ee displacement a served mask may be reused over
ORCHARD_CAPSULE_PAD = 0.005  # m: clearance kept for the perceived map's error (see docs/shield.md)


def make_orchard_shield(
    kin: ArmKinematics | None = None,
    horizon: int = 2,
    cls: type[ActionShield] = ActionShield,
    physics_lookahead=None,
    capsule_pad: float = ORCHARD_CAPSULE_PAD,
    **kwargs,
) -> ActionShield:
    """The composed shield (``ActionShield``, a ``Compose(ShieldMask, MaskedArgmax, OverridePenalty)``) for the
    orchard env (keys of docs/interfaces.md). ``kwargs`` go to ``ActionShield``.

    Defaults differ from the generic ones (measured figures: docs/shield.md, "Tuned for the orchard"):

    * ``selection="swept"``: the forearm capsule reaches 0.55 m behind the wrist, beyond any sensible radius
      around the end-effector.
    * ``horizon=2``: one primitive ahead (the paper's look-ahead) left the arm's lag after a step unguarded:
      with H = 1 the seeded fruit-seeking walks of tests/test_pipeline.py touched rigid branches on 4 steps
      each (``rigid``, ``hybrid``); with H = 2 on none. H = 3 masked the expert's approach corridors, which
      pass the rigid branches within 0.7-1.7 cm.
    * ``inflation="outer"``: contains the capsule's Minkowski sum with the k-sigma envelope for any Gaussian
      shape and is exact for a round one (clear at ``r + k sigma``); ``"additive"`` keeps a point-like Gaussian
      at ``k r`` (17 cm for the inflated palm), which is what boxed the expert in.
    * ``cache_margin=0.003`` with ``cache_max_dx`` tied to it (unless given): a mask computed with the capsules
      grown by the margin still holds wherever the served cache lets the end-effector go, so the inflation is
      exactly the displacement the cache allows. For this RPPR arm (yaw about the base axis, lift and reach
      translations, no wrist roll) no capsule point moves much farther than the TCP. With 1 cm steps this
      serves the cache across gripper steps only, which ``cache_break_actions=(OPEN, CLOSE)`` then also break,
      because they move the fingers that the pose criteria do not see.
    * ``capsule_pad=0.005``: every capsule grows by 5 mm as clearance for the perceived map's error. Surface
      Gaussians are a few mm wide and 2-4 cm apart where the branch is half seen; at 3 mm the expert touched
      ``hybrid`` seed 4's rigid branch on 1 step (6 steps at 0), at 5 mm on none (both with H = 1).
    * ``min_hits=2``: an obstacle must have been observed twice, so that one mislabelled pixel of the default
      detector noise (a one-hit "rigid" Gaussian on a flexible branch) does not mask a push. With it off, the
      shield overrode the push-and-grasp expert on 318 of 600 steps of ``random`` seed 0 and it never
      harvested; with noise off it overrode none.

    ``physics_lookahead=env`` (the unbatched orchard env the shield is appended to) replaces the Gaussian test
    by :class:`PhysicsLookahead` on that env's physics: the ground-truth mode, for tests and audits.
    """
    kin = kin or ArmKinematics()
    opts = dict(
        ee_pos_key=("arm", "ee_pos"),
        ee_quat_key=("arm", "ee_quat"),
        phase_key=("task", "phase"),
        selection="swept",
        max_obstacles=256,
        inflation="outer",
        cache_margin=ORCHARD_CACHE_MARGIN,
        cache_break_actions=(OPEN, CLOSE),
        map_keys={"hits": ("gaussians", "hits")},
        min_hits=2,
    )
    opts.update(kwargs)
    # the cache may serve a mask only as far as its margin covers: the displacement bound follows the margin
    opts.setdefault("cache_max_dx", opts["cache_margin"])
    predictor = ArmPrimitivePredictor(kin, horizon=horizon)
    if physics_lookahead is not None:
        opts["mask_fn"] = PhysicsLookahead(physics_lookahead, predictor)
    return cls(predictor, ArmCapsuleModel(kin, pad=capsule_pad), **opts)


class PhysicsLookahead:
    """Ground-truth mask for audits: the predicted configurations posed on a copy of the MuJoCo state.

    For every primitive and look-ahead step, the arm joints and finger slides of a private ``MjData`` copy are
    set to the predicted configuration (closure x finger travel), ``mj_forward`` runs MuJoCo's own collision
    detection on the real geoms, and a robot-rigid contact (the env's own ``info/rigid_contact`` pair masks)
    marks the primitive infeasible. Kinematic, not dynamic: branches are not deflected and the controller is not
    simulated, which is what the Gaussian mask predicts too. Slow-ish (8 x H ``mj_forward``); for tests and
    audits, not training.

    Args:
        env: the raw ``OrchardEnv`` (or a ``TransformedEnv`` around it) whose physics to copy.
        predictor: the same look-ahead the shield uses.
    """

    def __init__(self, env, predictor: ArmPrimitivePredictor) -> None:
        import mujoco

        self._mujoco = mujoco
        self.env = orchard_base(env)
        self.predictor = predictor
        task, physics = self.env.task, self.env.physics
        model = physics.model
        self.arm_qadr = model.jnt_qposadr[physics.bind(task.arm.joints).element_id].copy()
        self.finger_qadr = model.jnt_qposadr[physics.bind(task.gripper.finger_joints).element_id].copy()
        self.travel = float(task.gripper.TRAVEL)
        self.robot_mask, self.rigid_mask = task.contact_masks()

    def __call__(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(mask (8,) bool, margin (8,), n (1,))`` for one unbatched env state, the shape of
        ``ShieldMask.compute_mask``: True = no robot-rigid contact at any look-ahead step; the margin is
        ``h - H`` with ``h`` the clear steps before the first contact (0 when feasible, so the all-masked
        fallback picks the primitive whose contact comes latest); ``n`` counts the rigid contacts found."""
        if td.batch_dims:
            raise ValueError(f"PhysicsLookahead reads one physics: unbatched td expected, got {td.batch_size}")
        mj = self._mujoco
        physics = self.env.physics
        model = physics.model.ptr
        data = mj.MjData(model)
        src = physics.data.ptr
        data.qpos[:], data.qvel[:] = src.qpos, src.qvel
        if model.nmocap:
            data.mocap_pos[:], data.mocap_quat[:] = src.mocap_pos, src.mocap_quat
        cfg = self.predictor(td).double().numpy()  # (8, H, 5)
        A, H = cfg.shape[0], cfg.shape[1]
        clear = torch.full((A,), H, dtype=torch.float32)
        hits = 0
        for i in range(A):  # 8 primitives x H poses: a few dozen mj_forward calls
            for h in range(H):
                data.qpos[self.arm_qadr] = cfg[i, h, :4]
                data.qpos[self.finger_qadr] = cfg[i, h, 4] * self.travel
                mj.mj_forward(model, data)
                g = data.contact.geom[: data.ncon]
                if len(g) and bool(((self.robot_mask[g[:, 0]] & self.rigid_mask[g[:, 1]])
                                    | (self.robot_mask[g[:, 1]] & self.rigid_mask[g[:, 0]])).any()):
                    clear[i] = h
                    hits += 1
                    break
        margin = clear - H
        return margin >= 0, margin, torch.tensor([hits], dtype=torch.int64)
