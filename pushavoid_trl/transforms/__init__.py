"""TorchRL transforms of the pipeline."""
from pushavoid_trl.transforms.exclude import ExcludeSubtrees
from pushavoid_trl.transforms.gripper_mask import GripperNoOpMask
from pushavoid_trl.transforms.perception import (
    PROPRIO_DIM,
    PROPRIO_SLOTS,
    GaussianMap,
    GaussianRender,
    ProprioState,
    SemanticProbabilities,
    make_perception_transforms,
)
from pushavoid_trl.transforms.previous_primitive import (
    PREVIOUS_PRIMITIVE_KEY,
    PreviousPrimitive,
    previous_primitive_from_transitions,
)

__all__ = [
    "ExcludeSubtrees",
    "GripperNoOpMask",
    "PROPRIO_DIM",
    "PROPRIO_SLOTS",
    "PREVIOUS_PRIMITIVE_KEY",
    "PreviousPrimitive",
    "GaussianMap",
    "GaussianRender",
    "ProprioState",
    "SemanticProbabilities",
    "make_perception_transforms",
    "previous_primitive_from_transitions",
]
