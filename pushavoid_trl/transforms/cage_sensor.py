"""``cage_sensor``: what a branch is doing at the finger cage, an input an actor may read (an oracle sensor).

The eye-in-hand camera cannot see into the cage (``tests/test_camera_cage_view.py``: it sits 13 cm above the
approach axis, and its 56 deg vertical field of view misses the whole cage), so the Gaussian map rarely holds the
branch a closing gripper catches (``benchmarks/cage_visibility.py``: 14 of 173 closes), and no imitation of the
425-d observation tells a clear cage from a caught branch (docs/agents.md, "Session 23"). Two kinds, both
privileged and not in the paper; nothing reads either unless an actor is built to (``algo.cage_sensor``):

- ``true`` (``"flag"``, 1 wide): the task's own entrapment detector (``info/entrapment``: a branch, flexible or
  rigid, overlaps the cage cylinder) as a float, the upper bound of a one-bit in-hand proximity sensor;
- ``"geometry"`` (``CAGE_GEOMETRY_SLOTS`` x 5 wide): the nearest points of the tree's geoms to the cage cylinder
  (``info/cage_geometry``, ``HarvestTask.cage_geometry``), the upper bound of an in-hand range sensor: what a
  cloned actor would need if the clean choice depends on where the branches around the fingers are, which the
  one-bit flag does not say (docs/agents.md, "Session 24").

Built from torchrl's own transforms: a copy of the task's key under a new one (and, for the flag, a cast).
"""
from __future__ import annotations

import torch
from torchrl.envs.transforms import Compose, DTypeCastTransform, RenameTransform

from pushavoid_trl.conventions.gripper import CAGE_GEOMETRY_RANGE, CAGE_GEOMETRY_SLOTS

__all__ = ["CAGE_GEOMETRY_KEY", "CAGE_GEOMETRY_RANGE", "CAGE_GEOMETRY_SLOTS", "CAGE_SENSOR_KEY", "ENTRAPMENT_KEY",
           "cage_sensor_kind", "cage_sensor_option", "cage_sensor_width", "make_cage_sensor"]

CAGE_SENSOR_KEY = "cage_sensor"
ENTRAPMENT_KEY = ("info", "entrapment")
CAGE_GEOMETRY_KEY = ("info", "cage_geometry")
# the geometry sensor's slots (conventions.gripper): per tree geom, nearest first, (offset of its nearest point from
# the cage's centre in the cage's frame / range (3), signed distance / range (1), rigid (1)); empty: (0, 0, 0, 1, 0)
CAGE_SENSOR_WIDTHS = {"flag": 1, "geometry": 5 * CAGE_GEOMETRY_SLOTS}


def cage_sensor_kind(value, key: str = "cage_sensor") -> str | None:
    """``false`` -> ``None`` (no sensor), ``true`` -> ``"flag"``, ``"geometry"`` -> ``"geometry"`` (also ``"flag"``);
    anything else is a ``ValueError`` that names ``key``."""
    if value is False or value is None:
        return None
    if value is True:
        return "flag"
    if isinstance(value, str) and value in CAGE_SENSOR_WIDTHS:
        return value
    raise ValueError(f"{key} must be false, true (the one-bit flag) or 'geometry' (the nearest tree points), "
                     f"got {value!r}")


def cage_sensor_option(kind: str | None) -> bool | str:
    """The option value (``make_env(cage_sensor=...)``, ``algo.cage_sensor``, ``collect_expert.py cage_sensor=``)
    that asks for the sensor of ``kind``: ``False``, ``True`` (the flag) or ``"geometry"``."""
    return {None: False, "flag": True}.get(kind, kind)


def cage_sensor_width(kind: str | None) -> int:
    """How many inputs the sensor of ``kind`` (``cage_sensor_kind``) adds: 0, 1 or ``5 * CAGE_GEOMETRY_SLOTS``."""
    return 0 if kind is None else CAGE_SENSOR_WIDTHS[kind]


def make_cage_sensor(kind: str = "flag") -> Compose:
    """-> ``cage_sensor`` float32 at reset and after every step (the state the actor acts from): (..., 1), 1.0
    while the task's detector has a branch in the cage (``"flag"``), or (..., 5 * CAGE_GEOMETRY_SLOTS), the
    task's ``info/cage_geometry`` (``"geometry"``; the env must be built with ``cage_geometry=True``)."""
    if kind == "geometry":
        return Compose(RenameTransform(in_keys=[CAGE_GEOMETRY_KEY], out_keys=[CAGE_SENSOR_KEY], create_copy=True))
    if kind != "flag":
        raise ValueError(f"make_cage_sensor: kind must be 'flag' or 'geometry', got {kind!r}")
    return Compose(
        RenameTransform(in_keys=[ENTRAPMENT_KEY], out_keys=[CAGE_SENSOR_KEY], create_copy=True),
        DTypeCastTransform(torch.bool, torch.float32, in_keys=[CAGE_SENSOR_KEY]),
    )
