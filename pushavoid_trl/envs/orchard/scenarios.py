"""Seeded, procedural scenes: the paper's four lab scenarios and its topology-constrained random orchard.

A scene is plain geometry (numpy). The task places the tree's fixed slots from it, so every scenario shares
one compiled model. World frame: the arm's base is the origin, the robot looks along +x, the tree row runs
along y at x = ``TRUNK_X``, z is up. "Behind" means further along the line of sight from the observation
pose: every flexible branch that occludes crosses the line of sight between the camera and the fruit.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SCENARIOS = ("single_flexible", "multi_flexible", "rigid", "hybrid", "random")
LAB_SCENARIOS = SCENARIOS[:4]
# A mixture draws one family per episode, uniformly, from the env's seeded random state: "lab" trains on the
# distribution the paper's Table 3 evaluates (its four lab families) without one env per family.
MIXTURES = {"lab": LAB_SCENARIOS}
SCENE_SOURCES = SCENARIOS + tuple(MIXTURES)  # every name an env accepts
TRUNK_X = 1.0
TRUNK_RADIUS = 0.05
TREE_HEIGHT = 2.5
TREE_SPACING = 1.0
OBSERVATION_STANDOFF = 0.38  # tool-centre point to fruit, horizontally, at the observation pose (m)
N_SEGMENTS = 6


@dataclass
class FlexBranch:
    root: np.ndarray  # (3,) attachment point (on the trunk surface)
    direction: np.ndarray  # (3,) unit
    seg_len: float
    radius: float

    @property
    def tip(self) -> np.ndarray:
        return self.root + self.direction * self.seg_len * N_SEGMENTS


@dataclass
class RigidBranch:
    start: np.ndarray
    end: np.ndarray
    radius: float


@dataclass
class Scene:
    name: str
    trunk: np.ndarray  # (3,) base of the trunk
    fruit: np.ndarray  # (3,) centre
    fruit_radius: float
    flexible: list[FlexBranch] = field(default_factory=list)
    rigid: list[RigidBranch] = field(default_factory=list)
    neighbours: list[np.ndarray] = field(default_factory=list)  # other trunks of the row (rigid)

    def observation_point(self) -> np.ndarray:
        """Where the tool-centre point waits at the observation pose: in front of the fruit on the ray from
        the robot's base."""
        horiz = self.fruit[:2] / np.linalg.norm(self.fruit[:2])
        p = self.fruit.copy()
        p[:2] -= horiz * OBSERVATION_STANDOFF
        return p


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def trunk_point(trunk: np.ndarray, z: float, towards: np.ndarray) -> np.ndarray:
    """Point on the trunk surface at height z, on the side that faces ``towards``."""
    d = towards[:2] - trunk[:2]
    d = d / np.linalg.norm(d)
    return np.array([trunk[0] + TRUNK_RADIUS * d[0], trunk[1] + TRUNK_RADIUS * d[1], z])


def _occluding_branch(rng: np.random.RandomState, trunk: np.ndarray, fruit: np.ndarray, fruit_r: float,
                      eye: np.ndarray, spread: float) -> FlexBranch:
    """A flexible branch rooted on the trunk that crosses the camera-to-fruit line of sight in front of the
    fruit (at 1.5-3 fruit radii before its centre), i.e. the fruit lies strictly behind it."""
    sight = _unit(fruit - eye)
    ahead = fruit_r + rng.uniform(0.03, 0.07)
    cross = fruit - sight * ahead
    side = np.cross(sight, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, sight)
    cross = cross + side * rng.uniform(-spread, spread) * fruit_r + up * rng.uniform(-spread, spread) * fruit_r
    dz = rng.choice([-1.0, 1.0]) * rng.uniform(0.12, 0.35)
    root = trunk_point(trunk, cross[2] + dz, cross)
    direction = _unit(cross - root)
    seg_len = rng.uniform(0.085, 0.12)
    # extend past the crossing point by at least 10 cm
    while np.linalg.norm(cross - root) + 0.1 > seg_len * N_SEGMENTS and seg_len < 0.2:
        seg_len += 0.01
    return FlexBranch(root=root, direction=direction, seg_len=seg_len, radius=rng.uniform(0.009, 0.014))


def _sample_fruit(rng: np.random.RandomState, trunk: np.ndarray) -> tuple[np.ndarray, float]:
    r = rng.uniform(0.035, 0.045)
    y = trunk[1] + rng.choice([-1.0, 1.0]) * rng.uniform(0.08, 0.25)
    x = trunk[0] - rng.uniform(0.1, 0.16)
    z = rng.uniform(1.0, 1.6)
    return np.array([x, y, z]), r


def _eye(fruit: np.ndarray) -> np.ndarray:
    """Approximate camera centre at the observation pose (camera sits 11 cm behind, 13 cm above the TCP)."""
    horiz = np.append(fruit[:2] / np.linalg.norm(fruit[:2]), 0.0)
    return fruit - horiz * (OBSERVATION_STANDOFF + 0.11) + np.array([0.0, 0.0, 0.13])


def _rigid_near_path(rng: np.random.RandomState, trunk: np.ndarray, fruit: np.ndarray, fruit_r: float) -> RigidBranch:
    """A rigid branch from the trunk that passes above or below the straight approach, close enough that the
    gripper (palm radius 65 mm) would strike it on a straight line, far enough that the fruit stays visible."""
    horiz = np.append(_unit(fruit[:2]), 0.0)
    sgn = rng.choice([-1.0, 1.0])
    offset = rng.uniform(0.075, 0.095)
    mid = fruit - horiz * rng.uniform(0.12, 0.2) + np.array([0.0, 0.0, sgn * offset])
    start = trunk_point(trunk, mid[2] + sgn * rng.uniform(0.0, 0.06), mid)
    # it ends a little past the approach line: long enough to block a straight approach, short enough to stay
    # clear of the arm at the observation pose (and in the camera's view, so the map can know it)
    end = start + _unit(mid - start) * (np.linalg.norm(mid - start) + rng.uniform(0.03, 0.08))
    return RigidBranch(start=start, end=end, radius=rng.uniform(0.02, 0.03))


class _ObservationCamera:
    """The camera at a scene's observation pose (the arm's own FK and hand-eye), to keep rigid obstacles in view."""

    _kin = None

    def __init__(self, fruit: np.ndarray, width: int | None = None, height: int | None = None, margin_px: float = 2.0):
        import torch

        from pushavoid_trl.kinematics import ArmKinematics
        from pushavoid_trl.conventions.camera import EYE_IN_HAND

        if _ObservationCamera._kin is None:
            _ObservationCamera._kin = ArmKinematics(dtype=torch.float64)
        kin = _ObservationCamera._kin
        q = kin.observation_configuration(fruit, standoff=OBSERVATION_STANDOFF)
        self.pose = kin.camera_pose(torch.tensor(q, dtype=torch.float64)).numpy()
        width, height = width or EYE_IN_HAND.width, height or EYE_IN_HAND.height
        self.K = EYE_IN_HAND.intrinsics(width, height)
        self.size, self.margin = (width, height), margin_px

    def sees(self, p: np.ndarray) -> bool:
        c = self.pose[:3, :3].T @ (p - self.pose[:3, 3])
        if c[2] < 0.05:
            return False
        u = self.K[0, 0] * c[0] / c[2] + self.K[0, 2]
        v = self.K[1, 1] * c[1] / c[2] + self.K[1, 2]
        m = self.margin
        return m <= u <= self.size[0] - m and m <= v <= self.size[1] - m


def _visible_rigid_near_path(rng: np.random.RandomState, trunk: np.ndarray, fruit: np.ndarray, fruit_r: float,
                             camera: _ObservationCamera, tries: int = 100) -> RigidBranch:
    """A rigid branch near the approach whose part in front of the fruit is in the camera's view at the
    observation pose (what the robot can never see, its map cannot hold and its shield cannot avoid)."""
    for _ in range(tries):
        rb = _rigid_near_path(rng, trunk, fruit, fruit_r)
        if all(camera.sees(rb.start + t * (rb.end - rb.start)) for t in (0.5, 0.75, 1.0)):
            return rb
    raise RuntimeError(f"no visible rigid branch found in {tries} draws for fruit at {fruit}")


def check_scenario(name: str) -> str:
    """``name`` if an env accepts it (a family or a mixture), else the error every entry point raises."""
    if name not in SCENE_SOURCES:
        raise ValueError(f"unknown scenario {name!r}; expected one of {SCENE_SOURCES}")
    return name


def sample_scene(name: str, rng: np.random.RandomState) -> Scene:
    """Sample a scene of scenario ``name`` from ``rng`` (the env's seeded random state). A mixture
    (``MIXTURES``) first draws its family from ``rng``; the scene's ``name`` is that family."""
    check_scenario(name)
    if name in MIXTURES:
        family = MIXTURES[name]
        name = family[rng.randint(len(family))]
    trunk = np.array([TRUNK_X, rng.uniform(-0.08, 0.08), 0.0])
    fruit, fruit_r = _sample_fruit(rng, trunk)
    eye = _eye(fruit)
    scene = Scene(name=name, trunk=trunk, fruit=fruit, fruit_radius=fruit_r)
    if name == "single_flexible":
        scene.flexible = [_occluding_branch(rng, trunk, fruit, fruit_r, eye, spread=0.3)]
    elif name == "multi_flexible":
        scene.flexible = [_occluding_branch(rng, trunk, fruit, fruit_r, eye, spread=0.6)
                          for _ in range(rng.randint(2, 5))]
    elif name == "rigid":
        scene.rigid = [_visible_rigid_near_path(rng, trunk, fruit, fruit_r, _ObservationCamera(fruit))]
    elif name == "hybrid":
        scene.flexible = [_occluding_branch(rng, trunk, fruit, fruit_r, eye, spread=0.5)
                          for _ in range(rng.randint(1, 3))]
        scene.rigid = [_visible_rigid_near_path(rng, trunk, fruit, fruit_r, _ObservationCamera(fruit))]
    else:  # random: spindle canopy, scaffolds shorten with height, fruit behind 1-4 flexible branches
        scene.flexible = [_occluding_branch(rng, trunk, fruit, fruit_r, eye, spread=0.6)
                          for _ in range(rng.randint(1, 5))]
        for _ in range(rng.randint(1, 4)):
            z = rng.uniform(0.6, 2.2)
            length = 0.7 * (1.0 - (z - 0.6) / 2.0) + 0.15  # spindle: longer below, shorter above
            yaw = rng.choice([np.pi / 2, -np.pi / 2]) + rng.uniform(-0.35, 0.35)  # along the row
            d = np.array([np.cos(yaw), np.sin(yaw), rng.uniform(0.0, 0.3)])
            start = trunk_point(trunk, z, trunk + d)
            rb = RigidBranch(start=start, end=start + _unit(d) * length, radius=rng.uniform(0.018, 0.03))
            if _segment_distance(rb.start, rb.end, eye, fruit) > rb.radius + fruit_r + 0.04:
                scene.rigid.append(rb)  # scaffolds never hide the fruit completely
        scene.neighbours = [trunk + np.array([0.0, TREE_SPACING, 0.0]), trunk - np.array([0.0, TREE_SPACING, 0.0])]
    return scene


def _segment_distance(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray, n: int = 64) -> float:
    """Minimum distance between two segments (dense sampling of one, exact projection on the other)."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    p = a0 + t * (a1 - a0)
    d = b1 - b0
    s = np.clip(((p - b0) @ d) / (d @ d), 0.0, 1.0)[:, None]
    return float(np.min(np.linalg.norm(p - (b0 + s * d), axis=1)))


def occludes(branch: FlexBranch, eye: np.ndarray, fruit: np.ndarray, fruit_r: float) -> bool:
    """True when the branch crosses the eye-to-fruit line of sight in front of the fruit."""
    d = _segment_distance(branch.root, branch.tip, eye, fruit - _unit(fruit - eye) * fruit_r)
    return d < branch.radius + fruit_r
