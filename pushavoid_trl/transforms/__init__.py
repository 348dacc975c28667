"""TorchRL transforms of the pipeline."""
from pushavoid_trl.transforms.cage_sensor import CAGE_SENSOR_KEY, make_cage_sensor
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
    PRIMITIVE_HISTORY_KEY,
    PreviousPrimitive,
    make_primitive_history,
    previous_primitive_from_transitions,
    primitive_history_from_transitions,
)
from pushavoid_trl.transforms.shield import ActionShield, MaskedArgmax, OverridePenalty, ShieldMask, make_shield

__all__ = [
    "ActionShield",
    "CAGE_SENSOR_KEY",
    "ExcludeSubtrees",
    "GripperNoOpMask",
    "PROPRIO_DIM",
    "PROPRIO_SLOTS",
    "MaskedArgmax",
    "OverridePenalty",
    "PREVIOUS_PRIMITIVE_KEY",
    "PRIMITIVE_HISTORY_KEY",
    "PreviousPrimitive",
    "GaussianMap",
    "GaussianRender",
    "ProprioState",
    "SemanticProbabilities",
    "ShieldMask",
    "make_cage_sensor",
    "make_perception_transforms",
    "make_primitive_history",
    "make_shield",
    "previous_primitive_from_transitions",
    "primitive_history_from_transitions",
]
