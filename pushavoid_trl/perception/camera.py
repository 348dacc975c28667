"""Re-export: the camera model lives in :mod:`pushavoid_trl.conventions.camera` (kept for old imports)."""
from pushavoid_trl.conventions.camera import *  # noqa: F401,F403
from pushavoid_trl.conventions.camera import (  # noqa: F401
    BETA, ETA, EYE_IN_HAND, MJ_TO_CV, CameraSpec, check_rigid_transform, horizontal_fov_deg, intrinsics_from_fovy,
    mujoco_camera_pose, pixel_rays, project_points, scale_intrinsics,
)
