"""TorchRL transforms of the pipeline."""
from pushavoid_trl.transforms.perception import (
    PROPRIO_DIM,
    PROPRIO_SLOTS,
    GaussianMap,
    GaussianRender,
    ProprioState,
    SemanticProbabilities,
    make_perception_transforms,
)

__all__ = [
    "PROPRIO_DIM",
    "PROPRIO_SLOTS",
    "GaussianMap",
    "GaussianRender",
    "ProprioState",
    "SemanticProbabilities",
    "make_perception_transforms",
]
