"""Geometry of the 3-finger gripper: the one source for the MJCF entity, the shield's capsules and the expert.

Wrist frame: x along the approach (the fingers point along +x), fingers at 120 deg around it. Each finger is
a capsule from x = FINGER_X[0] to FINGER_X[1] at radial offset r(c) = R_OPEN + c * (R_CLOSED - R_OPEN),
c in [0, 1] the closure; the palm is a disc of PALM_RADIUS from x = 0 to PALM_LENGTH.
"""
from __future__ import annotations

import math

FINGER_ANGLES = (math.pi / 2, math.pi / 2 + 2 * math.pi / 3, math.pi / 2 + 4 * math.pi / 3)  # rad, top first
R_OPEN = 0.060  # m, finger axis from the approach axis when open (120 mm maximal opening)
R_CLOSED = 0.012  # m, when closed
TRAVEL = 0.048  # m, slide travel open -> closed (R_OPEN - R_CLOSED, written as a literal to keep it exact)
FINGER_X = (0.02, 0.125)  # m, finger capsule from / to along the approach axis
FINGER_RADIUS = 0.009  # m
PALM_RADIUS = 0.065  # m, the gripper's widest part
PALM_LENGTH = 0.02  # m
OPEN_CLOSURE = 0.1  # `gripper/state` at or below this counts as open (fingers held by a branch rest near 0.08)
CLOSED_CLOSURE = 0.85  # at or above this counts as closed (the expert's closed bundle; a fruit is grasped below it)
# the oracle geometry cage sensor (transforms/cage_sensor.py, HarvestTask.cage_geometry): the nearest point of each
# of the CAGE_GEOMETRY_SLOTS nearest tree geoms within CAGE_GEOMETRY_RANGE of the cage's detector cylinder
CAGE_GEOMETRY_SLOTS = 6
CAGE_GEOMETRY_RANGE = 0.2  # m

assert math.isclose(R_OPEN - R_CLOSED, TRAVEL), "gripper travel must be R_OPEN - R_CLOSED"
