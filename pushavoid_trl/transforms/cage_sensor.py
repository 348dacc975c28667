"""``cage_sensor``: 1.0 while a branch is inside the finger cage, an input an actor may read (an oracle sensor).

The eye-in-hand camera cannot see into the cage (``tests/test_camera_cage_view.py``: it sits 13 cm above the
approach axis, and its 56 deg vertical field of view misses the whole cage), so the Gaussian map rarely holds the
branch a closing gripper catches (``benchmarks/cage_visibility.py``: 14 of 173 closes), and no imitation of the
425-d observation tells a clear cage from a caught branch (docs/agents.md, "Session 23"). This key is the
task's own entrapment detector (``info/entrapment``: a branch, flexible or rigid, overlaps the cage cylinder),
exposed beside ``observation`` (unchanged) as a float: the upper bound of what an in-hand proximity sensor
would give the actor. It is privileged, and not in the paper; nothing reads it unless an actor is built to
(``algo.cage_sensor``).

Built from torchrl's own transforms: a copy of the flag under a new key, then a cast to float32.
"""
from __future__ import annotations

import torch
from torchrl.envs.transforms import Compose, DTypeCastTransform, RenameTransform

__all__ = ["CAGE_SENSOR_KEY", "ENTRAPMENT_KEY", "make_cage_sensor"]

CAGE_SENSOR_KEY = "cage_sensor"
ENTRAPMENT_KEY = ("info", "entrapment")


def make_cage_sensor() -> Compose:
    """-> ``cage_sensor`` (..., 1) float32, 1.0 while the task's detector has a branch in the cage, at reset and
    after every step (the state the actor acts from)."""
    return Compose(
        RenameTransform(in_keys=[ENTRAPMENT_KEY], out_keys=[CAGE_SENSOR_KEY], create_copy=True),
        DTypeCastTransform(torch.bool, torch.float32, in_keys=[CAGE_SENSOR_KEY]),
    )
