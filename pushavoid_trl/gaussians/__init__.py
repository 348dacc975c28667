"""The semantic Gaussian map: construction and fusion (map), splatting (render), queries (geometry), PLY export (ply)."""
from pushavoid_trl.gaussians.geometry import estimate_fruit_center, min_distance_to_class
from pushavoid_trl.gaussians.map import (
    MAP_KEYS,
    GaussianMapConfig,
    empty_map,
    one_shot_covariance,
    sigma_axial,
    update_map,
)
from pushavoid_trl.gaussians.ply import export_ply, read_ply
from pushavoid_trl.gaussians.render import RenderConfig, pool_render, render_gaussians

__all__ = [
    "MAP_KEYS",
    "GaussianMapConfig",
    "RenderConfig",
    "empty_map",
    "estimate_fruit_center",
    "export_ply",
    "min_distance_to_class",
    "one_shot_covariance",
    "pool_render",
    "read_ply",
    "render_gaussians",
    "sigma_axial",
    "update_map",
]
