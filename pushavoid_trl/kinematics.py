"""The arm's kinematics from its own MJCF, via pytorch-kinematics: FK, camera pose, differential IK, capsules.

The env, the shield's look-ahead and the planners all use this one chain, so the shield predicts
exactly the motion that the env executes. Everything is batched: one call serves all candidates or envs.
"""
from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np
import pytorch_kinematics as pk
import pytorch_kinematics.mjcf as _pk_mjcf
import pytorch_kinematics.transforms as pk_tf
import torch

from pushavoid_trl.conventions import gripper as gripper_geometry

# package data (pyproject's [tool.setuptools.package-data]): ships inside the wheel, found wherever it is installed
ARM_XML = Path(str(resources.files("pushavoid_trl") / "assets" / "arm.xml"))
JOINTS = ("yaw", "lift", "reach", "wrist")
END_LINK = "wrist_link"
STEP = 0.01  # Cartesian primitive step (m), paper section 2.6

# The 8 primitives: (+x, -x, +y, -y, +z, -z, open, close). Row i is the Cartesian step of primitive i.
PRIMITIVE_NAMES = ("+x", "-x", "+y", "-y", "+z", "-z", "open", "close")
PRIMITIVE_DIRECTIONS = torch.tensor(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0, 0, 0], [0, 0, 0]],
    dtype=torch.float32,
)
OPEN, CLOSE = 6, 7


class _JointTypeMap(dict):
    """pytorch-kinematics 0.10 keys its joint map by mujoco enums, which mujoco 4 no longer hashes equal to
    the numpy ints that ``MjModel.jnt_type`` holds (KeyError: np.int32(3)). Look missing keys up by int."""

    def __missing__(self, key):
        for k, v in self.items():
            if int(k) == int(key):
                return v
        raise KeyError(key)


_pk_mjcf.JOINT_TYPE_MAP = _JointTypeMap(_pk_mjcf.JOINT_TYPE_MAP)


def _site_transform(model: mujoco.MjModel, name: str) -> np.ndarray:
    """The site's pose in its parent body (4x4)."""
    sid = model.site(name).id
    T = np.eye(4)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.site_quat[sid])
    T[:3, :3] = rot.reshape(3, 3)
    T[:3, 3] = model.site_pos[sid]
    return T


class ArmKinematics:
    """Batched FK / Jacobian / differential IK of the RPPR arm.

    ``q`` is (..., 4): yaw (rad), lift (m), reach (m), wrist (rad). Poses are world frame
    (the arm's base is the world origin).
    """

    # Bounding capsules of the robot for the shield, in the wrist frame (a, b, radius) plus the forearm.
    # Fingers follow the gripper closure: radial offset r(c) = r_open + c * (r_closed - r_open).
    # The gripper's numbers come from pushavoid_trl.conventions.gripper, as the MJCF entity's do.
    FINGER_ANGLES = gripper_geometry.FINGER_ANGLES
    FINGER_R_OPEN, FINGER_R_CLOSED = gripper_geometry.R_OPEN, gripper_geometry.R_CLOSED
    FINGER_X = gripper_geometry.FINGER_X
    FINGER_RADIUS = gripper_geometry.FINGER_RADIUS
    PALM_RADIUS, PALM_LENGTH = gripper_geometry.PALM_RADIUS, gripper_geometry.PALM_LENGTH

    def __init__(self, xml_path: str | Path = ARM_XML, dtype: torch.dtype = torch.float32, damping: float = 1e-3):
        xml = Path(xml_path).read_text()
        self.chain = pk.build_serial_chain_from_mjcf(xml, END_LINK).to(dtype=dtype)
        names = self.chain.get_joint_parameter_names()
        if tuple(names) != JOINTS:
            raise ValueError(f"arm MJCF joints are {names}, expected {JOINTS}")
        model = mujoco.MjModel.from_xml_path(str(xml_path))
        self.dtype = dtype
        self.lower = torch.tensor([model.joint(j).range[0] for j in JOINTS], dtype=dtype)
        self.upper = torch.tensor([model.joint(j).range[1] for j in JOINTS], dtype=dtype)
        self.T_tcp = torch.tensor(_site_transform(model, "tcp"), dtype=dtype)
        cam = _site_transform(model, "camera_mount")
        # Hand-eye: camera site frame (MuJoCo camera axes set by the camera entity: looks along the wrist's
        # +x with +z up) -> OpenCV optical frame (x right = -y_wrist, y down = -z_wrist, z forward = +x_wrist).
        R_cv = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
        T_cam = cam.copy()
        T_cam[:3, :3] = cam[:3, :3] @ R_cv
        self.T_hand_eye = torch.tensor(T_cam, dtype=dtype)
        self._damping = damping
        # built once: pytorch-kinematics turns a (B, 3) tool offset into a new Transform3d on every Jacobian call
        # (~70 us here), and a (1, 4, 4) tool broadcasts over the batch to the same products
        self._tcp_tool = pk_tf.Transform3d(pos=self.T_tcp[:3, 3][None], dtype=dtype)
        self._damping_eye = damping**2 * torch.eye(3, dtype=dtype)

    @property
    def damping(self) -> float:
        """The damped least squares' damping, fixed at construction (``_damping_eye`` is built from it)."""
        return self._damping

    # ----------------------------------------------------------------------------------------- poses
    def wrist_pose(self, q: torch.Tensor) -> torch.Tensor:
        q = torch.as_tensor(q, dtype=self.dtype)
        batch = q.shape[:-1]
        return self.chain.forward_kinematics(q.reshape(-1, 4)).get_matrix().reshape(*batch, 4, 4)

    def fk(self, q: torch.Tensor) -> dict[str, torch.Tensor]:
        q = torch.as_tensor(q, dtype=self.dtype)
        batch = q.shape[:-1]
        frames = self.chain.forward_kinematics(q.reshape(-1, 4), end_only=False)
        return {k: v.get_matrix().reshape(*batch, 4, 4) for k, v in frames.items()}

    def ee_pose(self, q: torch.Tensor) -> torch.Tensor:
        return self.wrist_pose(q) @ self.T_tcp

    def camera_pose(self, q: torch.Tensor) -> torch.Tensor:
        """World<-camera in the OpenCV optical frame (FK plus hand-eye)."""
        return self.wrist_pose(q) @ self.T_hand_eye

    def ee_jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """Positional Jacobian (..., 3, 4) of the tool-centre point."""
        q = torch.as_tensor(q, dtype=self.dtype)
        batch = q.shape[:-1]
        J = self.chain.jacobian(q.reshape(-1, 4), locations=self._tcp_tool)
        return J[:, :3].reshape(*batch, 3, 4)

    # ------------------------------------------------------------------------------------------- IK
    def ik_step(self, q: torch.Tensor, dx: torch.Tensor, iters: int = 1) -> torch.Tensor:
        """Joint targets that move the tool-centre point by ``dx`` (..., 3): damped least squares on the
        positional Jacobian, optionally refined against FK, clamped to the joint ranges. For 0.01 m steps
        one linearisation is exact to ~0.1 mm (the curvature error of a 1.7 deg yaw step at 0.6 m), so the
        env uses ``iters=1``: a single batched Jacobian call. The wrist roll does not move the tool-centre
        point (its column is 0), so damped least squares leaves it where it is."""
        q = torch.as_tensor(q, dtype=self.dtype)
        dx = torch.as_tensor(dx, dtype=self.dtype)
        q_new = self._dls(q, dx)
        if iters > 1:
            target = self.ee_pose(q)[..., :3, 3] + dx
            for _ in range(iters - 1):
                q_new = self._dls(q_new, target - self.ee_pose(q_new)[..., :3, 3])
        return q_new

    def _dls(self, q: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
        J = self.ee_jacobian(q)
        JJt = J @ J.transpose(-1, -2) + self._damping_eye
        dq = (J.transpose(-1, -2) @ torch.linalg.solve(JJt, dx.unsqueeze(-1))).squeeze(-1)
        return torch.clamp(q + dq, self.lower, self.upper)

    def primitive_targets(self, q: torch.Tensor, horizon: int = 1, step: float = STEP) -> torch.Tensor:
        """Joint configurations (..., 8, horizon, 4) after repeating each primitive 1..horizon times.
        Gripper primitives leave the arm in place."""
        q = torch.as_tensor(q, dtype=self.dtype)
        qs = q.unsqueeze(-2).expand(*q.shape[:-1], 8, 4)
        out = []
        dirs = PRIMITIVE_DIRECTIONS.to(self.dtype) * step
        for _ in range(horizon):
            qs = self.ik_step(qs, dirs.expand(*q.shape[:-1], 8, 3), iters=1)
            out.append(qs)
        return torch.stack(out, dim=-2)

    # ------------------------------------------------------------------------------------- capsules
    def capsules(self, q: torch.Tensor, closure: torch.Tensor | float = 0.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Bounding capsules (3 fingers, palm, forearm) as segment endpoints a, b (..., 5, 3) and radii (5,)."""
        q = torch.as_tensor(q, dtype=self.dtype)
        closure = torch.as_tensor(closure, dtype=self.dtype).expand(q.shape[:-1])
        W = self.wrist_pose(q)
        r = self.FINGER_R_OPEN + closure * (self.FINGER_R_CLOSED - self.FINGER_R_OPEN)  # (...,)
        pts_a, pts_b = [], []
        for ang in self.FINGER_ANGLES:
            y = r * math.cos(ang)
            z = r * math.sin(ang)
            for x, dst in ((self.FINGER_X[0], pts_a), (self.FINGER_X[1], pts_b)):
                dst.append(torch.stack([torch.full_like(y, x), y, z, torch.ones_like(y)], dim=-1))
        zeros = torch.zeros_like(r)
        ones = torch.ones_like(r)
        # palm: short fat capsule across the finger roots; forearm: the boom behind the wrist
        pts_a.append(torch.stack([zeros, zeros, zeros, ones], -1))
        pts_b.append(torch.stack([zeros + self.PALM_LENGTH, zeros, zeros, ones], -1))
        pts_a.append(torch.stack([zeros - 0.55, zeros, zeros, ones], -1))
        pts_b.append(torch.stack([zeros - 0.03, zeros, zeros, ones], -1))
        a = torch.stack(pts_a, -2)  # (..., 5, 4) in wrist frame
        b = torch.stack(pts_b, -2)
        a_w = (W.unsqueeze(-3) @ a.unsqueeze(-1)).squeeze(-1)[..., :3]
        b_w = (W.unsqueeze(-3) @ b.unsqueeze(-1)).squeeze(-1)[..., :3]
        radii = torch.tensor([self.FINGER_RADIUS] * 3 + [self.PALM_RADIUS, 0.04], dtype=self.dtype)
        return a_w, b_w, radii

    # ------------------------------------------------------------------------------------- helpers
    def observation_configuration(self, target: np.ndarray, standoff: float = 0.38) -> np.ndarray:
        """Joint configuration whose tool-centre point looks at ``target`` from ``standoff`` metres in front
        of it along the horizontal ray from the base (closed form for the RPPR geometry)."""
        x, y, z = (float(v) for v in target)
        yaw = math.atan2(y, x)
        radial = math.hypot(x, y) - standoff
        q = torch.tensor([yaw, z, 0.0, 0.0], dtype=self.dtype)
        # solve lift and reach from the TCP offset at this yaw (lift and reach enter linearly)
        p0 = self.ee_pose(q)[:3, 3]
        tcp_radial0 = math.hypot(float(p0[0]), float(p0[1]))
        q[1] = z - (float(p0[2]) - z)
        q[2] = radial - tcp_radial0
        q = torch.clamp(q, self.lower, self.upper)
        return q.numpy().astype(np.float64)
