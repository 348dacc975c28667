"""Pinhole camera model and the eye-in-hand camera's spec, shared by the simulator, the Gaussian map and the renderer.

This is a base module: the world (``envs/orchard``), perception and the Gaussian map import it; it imports
nothing of the project, so none of them needs to import another for a convention.

Conventions (used by every stage, see docs/interfaces.md):
- ``camera/pose`` is the world<-camera rigid transform in the OpenCV optical frame
  (x right, y down, z forward). MuJoCo cameras look along their -z axis with +y up, so the
  optical frame is the MuJoCo camera frame rotated by diag(1, -1, -1).
- ``camera/intrinsics`` is K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels, with pixel
  (row i, column j) centred at (u, v) = (j + 0.5, i + 0.5).
- ``camera/depth`` is z-depth (along the optical axis) in metres; 0 means no return.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

# Depth-noise model of the paper's ToF camera, Eq. (1): sigma_z = ETA * d^2 + BETA (d in m);
# a least-squares fit to the manufacturer's +-4 mm + 0.25% x depth curve.
ETA = 4.48e-4  # 1/m
BETA = 6.65e-3  # m



@dataclass(frozen=True)
class CameraSpec:
    """The eye-in-hand ToF camera: MuJoCo vertical FOV (deg), image size (px) and depth range (m).

    FOV 81 x 56 deg: 64 x 40 px keeps square pixels, 2 atan(1.6 tan 28 deg) = 80.8 deg horizontal.
    """

    fovy_deg: float = 56.0
    width: int = 64
    height: int = 40
    max_range: float = 3.0

    def intrinsics(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """K at this spec's size, or at another (``width``, ``height``) with the same vertical FOV."""
        return intrinsics_from_fovy(self.fovy_deg, width or self.width, height or self.height)


# The one camera of the world; every default size / FOV in the project reads it.
EYE_IN_HAND = CameraSpec()

# MuJoCo camera frame -> OpenCV optical frame.
MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


def intrinsics_from_fovy(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """K for a MuJoCo camera: MuJoCo fixes the vertical FOV and keeps pixels square."""
    fy = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
    return np.array([[fy, 0.0, width / 2.0], [0.0, fy, height / 2.0], [0.0, 0.0, 1.0]])


def horizontal_fov_deg(fovy_deg: float, width: int, height: int) -> float:
    return math.degrees(2.0 * math.atan(width / height * math.tan(math.radians(fovy_deg) / 2.0)))


def mujoco_camera_pose(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """World<-camera (OpenCV frame) 4x4 from MuJoCo's ``data.cam_xpos`` / ``data.cam_xmat``."""
    pose = np.eye(4)
    pose[:3, :3] = np.asarray(cam_xmat).reshape(3, 3) @ MJ_TO_CV
    pose[:3, 3] = cam_xpos
    return pose


def check_rigid_transform(pose: torch.Tensor, atol: float = 1e-3, name: str = "camera/pose") -> None:
    """Raise ValueError unless ``pose`` (..., 4, 4) is a proper rigid transform."""
    if pose.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {tuple(pose.shape)}")
    if not torch.isfinite(pose).all():
        raise ValueError(f"{name} is not a rigid transform: it holds NaN or inf")
    rot = pose[..., :3, :3].double()
    eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
    ortho_err = (rot.transpose(-1, -2) @ rot - eye).abs().amax()
    det = torch.linalg.det(rot)
    bottom = pose[..., 3, :].double()
    bottom_ref = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=rot.dtype, device=rot.device)
    if ortho_err > atol or (det - 1).abs().amax() > atol or (bottom - bottom_ref).abs().amax() > atol:
        raise ValueError(
            f"{name} is not a rigid transform: |R^T R - I| = {float(ortho_err):.2e}, "
            f"det R = {float(det.flatten()[0]):.4f}, bottom row = {bottom.flatten()[:4].tolist()}"
        )


def pixel_rays(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Unit-depth rays (..., H, W, 3) in the optical frame: X = ray * depth.

    ``K`` may carry leading batch dims (..., 3, 3); the rays then carry them too.
    """
    K = torch.as_tensor(K)
    v, u = torch.meshgrid(
        torch.arange(height, dtype=K.dtype, device=K.device) + 0.5,
        torch.arange(width, dtype=K.dtype, device=K.device) + 0.5,
        indexing="ij",
    )
    fx = K[..., 0, 0, None, None]
    fy = K[..., 1, 1, None, None]
    cx = K[..., 0, 2, None, None]
    cy = K[..., 1, 2, None, None]
    x = (u - cx) / fx
    y = (v - cy) / fy
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def project_points(points_cam: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates (u, v) (..., 2) and z-depth (...,) of optical-frame points (..., 3).

    ``K`` (..., 3, 3) broadcasts against the points' leading dims (insert singleton dims as needed).
    Points with z <= 0 get a finite but meaningless (u, v); callers mask them with z.
    """
    z = points_cam[..., 2]
    zs = z.clamp_min(1e-6)
    u = K[..., 0, 0] * points_cam[..., 0] / zs + K[..., 0, 2]
    v = K[..., 1, 1] * points_cam[..., 1] / zs + K[..., 1, 2]
    return torch.stack([u, v], dim=-1), z


def scale_intrinsics(K: torch.Tensor, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> torch.Tensor:
    """K for the same camera rendered at another resolution (pixel-centre convention preserved)."""
    sy = dst_hw[0] / src_hw[0]
    sx = dst_hw[1] / src_hw[1]
    scale = torch.tensor([[sx], [sy], [1.0]], dtype=K.dtype, device=K.device)
    return K * scale
