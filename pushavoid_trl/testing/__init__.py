"""Small, self-contained scenes for testing and benchmarking the reusable stages (no MuJoCo)."""

from pushavoid_trl.testing.toy_scene import (
    PointRobotCapsules,
    PointRobotGaussianEnv,
    PointRobotPredictor,
    ball_ellipsoid_distance,
)

__all__ = ["PointRobotGaussianEnv", "PointRobotPredictor", "PointRobotCapsules", "ball_ellipsoid_distance"]
