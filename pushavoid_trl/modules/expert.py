"""The paper's anthropomorphic push-and-grasp expert (section 2.4), with privileged simulator geometry.

**Privileged.** Like the paper's expert, this policy reads the simulator's ground truth: it holds a reference
to the raw :class:`~pushavoid_trl.envs.torchrl_env.OrchardEnv` and reads the scene (``env.task.scene``: fruit,
flexible and rigid branches), the live flexible-branch skeletons (``env.physics.bind(geom).xpos/xmat``) and the
fruit position. It is a demonstrator for behaviour cloning, never a deployable policy.

The heuristic, in our world frame (arm base at the origin, robot looks along +x, approach axis ``h`` = the
horizontal ray from the base through the fruit, ``z`` up; the paper's XOZ plane is the plane spanned by ``h``
and ``z``):

1. **Branch skeletons.** The two flexible branches nearest the approach corridor (observation pose -> fruit)
   are selected; each branch's skeleton is its chain of 6 capsule axes, read live from the physics.
2. **Baseline and push direction.** Each branch's key point is its skeleton point nearest the approach ray
   in front of the fruit. Two branches: the baseline joins the two key points; one branch: the baseline is
   the branch's own direction at its key point. The push direction ``n`` is the baseline's normal in the
   XOZ plane, taken on the upper side (``n . z > 0``).
3. **Guide point.** ``G = K + n * (palm radius + branch radius + margin)``, K the mean key point: where the
   paper's push carries the branches, beyond the gripper radius, i.e. clear of the finger cage. In our world
   the push is executed from below with the fingers closed into a compact bundle: the gripper passes under
   the branches, rises into them at ``lift_back`` (0.095 m) before the fruit and sweeps them up and onto the
   top finger, to ``sweep_overshoot`` (0.04 m) above the approach axis, then settles back onto the axis.
   A branch pushed to rest against the top finger stays outside the cage; one left beside the gripper falls
   into a gap between two fingers (the entrapment the straight-in pilot suffers). Rising to G's height
   instead (``guide_sweep=True``) was measured and trapped more (multi_flexible seeds 0-9: 356 entrapment
   steps against 231), so the fixed overshoot is the default and G is reported in ``plan_info``.
4. **Pre-grasp waypoint.** The paper's offset (z - 0.45, y + 0.4) in its camera-aligned fruit frame (optical
   z forward, optical y down) reads "0.45 back along the approach axis and 0.4 below the fruit". Here it is
   ``fruit - a * h - b * z`` with (a, b) = s * (0.45, 0.4), s = 1/3 (a = 0.15 m, b = 0.133 m): our
   observation standoff is only 0.38 m, so the paper's 0.45 m would lie behind the observation pose, while
   s = 1/3 keeps the waypoint in front of every branch crossing (0.065-0.115 m before the fruit centre) and
   far enough below the axis that the closed bundle and the palm (radius 65 mm) pass under the branches.
5. **Grasp and place.** From the swept pose the gripper opens (the top finger lifts the branch further),
   goes straight in to the live fruit position, closes until the task reports the grasp, retreats along the
   reverse of its approach (the stem breaks on the pull), flies to the bin drop point and opens.
6. **Rigid branches** (``rigid``, ``hybrid``, ``random``) are avoided by planning: the push path and a
   family of detours (pass height -0.133..+0.13 m, rise depth, grasp height offset -0.03..+0.03 m on the
   primitive lattice) are checked, retreat included, against the trunk, the rigid branches and the
   neighbour trunks with the robot's bounding capsules (:meth:`ArmKinematics.capsules` at the path's
   closed-form joint configurations). The least-deviating path with ``rigid_margin`` clearance is taken
   (none: the one with the largest clearance). Blocked on the way in, the expert backs off and re-plans
   without that path (at most ``max_replans`` times).
7. **Lookahead** (``lookahead=True``, the default since session 17; not in the paper). When it plans (the episode's
   start, or a hand-over from another policy, ``start_over``) the expert rehearses its plan and a few variants of it
   (``LOOKAHEAD_VARIANTS``: other push directions, a wider branch reach, a higher sweep, pushing or sideways-shifted
   detours; then ``NEAR_FRUIT_VARIANTS``, the sweep nearer the fruit) on a camera-less copy of the env brought to
   the env's current state (``replay_history``: the episode's scene, ``HarvestTask.replay_scene``, then the
   primitives executed so far), each until ``lookahead_steps`` after the grasp, and keeps the one with a grasp, no
   rigid contact, the fewest severe and then the fewest trapped steps. On the bare env a rehearsal is the episode
   itself, step for step; through the shield and perception it is a forecast. A privileged demonstrator may plan
   with the simulator it reads anyway; the learner never sees the rehearsals.

Waypoints are connected by 0.01 m Cartesian primitives (the env's differential IK executes them): each
step takes the primitive that best reduces the error to the current waypoint. The expert writes both forms
of its action: the primitive index (``action_key``, for the raw env) and the preference vector
(``pref_key``, :func:`graded_preference`: +1 for the chosen primitive, every other Cartesian primitive graded by
how far one step along it advances the current waypoint, -1 for the unchosen gripper commands), so that its
data trains the preference actor directly and a shield that masks its first choice falls to its second.
"""
from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import step_mdp

from dm_control import composer

from pushavoid_trl.conventions.gripper import CLOSED_CLOSURE, FINGER_ANGLES, OPEN_CLOSURE, PALM_RADIUS
from pushavoid_trl.envs.orchard import scenarios as sc
from pushavoid_trl.envs.orchard.task import BIN_POS, GRASPING, PLACING
from pushavoid_trl.envs.torchrl_env import MAX_STEPS, BatchedOrchardEnv, make_orchard_env, orchard_base
from pushavoid_trl.geometry import closest_segment_points
from pushavoid_trl.kinematics import CLOSE, OPEN, PRIMITIVE_DIRECTIONS, STEP, ArmKinematics
from pushavoid_trl.modules.pipeline_copy import PipelineCopy, replay_episode, supports_copy
from pushavoid_trl.modules.shield_forecast import ShieldForecast, pipeline_shield

PAPER_PREGRASP_OFFSET = (0.45, 0.4)  # (back along the approach axis, below), paper section 2.4, metres
PLACES = ("reverse", "direct")  # ExpertConfig.place
PLACE_HEIGHTS = (0.35, 0.65)  # m over the bin's base: the direct place's release height is the TCP's, clamped to this:
                              # over the bin's 0.2 m walls, and 15 cm under the release box's 0.8 m top, since the
                              # held fruit sits up to 3 cm over the TCP and a clone opens a step or two off (at 0.75
                              # one let go with the fruit at 0.851: docs/expert.md "Session 39")


@dataclass
class ExpertConfig:
    pregrasp_scale: float = 1.0 / 3.0  # s: pre-grasp offset = s * (0.45 back, 0.4 below)
    guide_margin: float = 0.015  # beyond palm radius + branch radius (m)
    sweep_overshoot: float = 0.04  # rise above the approach axis at the end of the sweep (m)
    tol: float = 0.0055  # waypoint reached: every axis within this (the primitives move on a 0.01 m lattice)
    stall_steps: int = 25  # no progress for this many steps: give the waypoint up
    grip_stall_steps: int = 1  # fingers that have not moved for this many steps are blocked: carry on. A branch that
                               # holds the opening fingers (near 0.1-0.4 closure) is in or at the cage: 4 (sessions
                               # 7-12) waited 5 + 4 steps with it there, 1 waits 2 + 1 (session 13, bare env, 20 seeds
                               # x 5: severe entrapment in 8 episodes instead of 11, 0.1-0.3 s shorter; docs/expert.md)
    max_replans: int = 2  # blocked on the way in: back off and plan another path, at most this often
    recover_back: float = 0.12  # how far to back off along the approach axis (m)
    guide_sweep: bool = False  # rise to the guide point's height instead of sweep_overshoot (measured worse)
    open_at_sweep: bool = False  # open at the top of the sweep, settle onto the axis open (measured worse)
    open_below: bool = False  # open under the branches and rise into them open (measured worse)
    max_close_steps: int = 12  # closes at the fruit without a grasp: re-open and retry
    rigid_margin: float = 0.015  # required capsule clearance to rigid geometry (m): the 0.01 m staircase plus
                                 # room for the shield's pad and cache margin (0.01 left rigid/hybrid plans at
                                 # 1.0-1.3 cm where 1.6-2.4 cm existed, docs/learning_signal.md)
    grasp_heights: tuple[float, ...] = (0.0, -0.01, 0.01, -0.02, 0.02, -0.03, 0.03)  # grasp offsets above the
                              # fruit centre (m) a detour may take, on the 0.01 m primitive lattice; +-0.03 still
                              # grasps (fruit radius 0.035-0.045) and clears the rigid branch by 1-2.4 cm
    grasp_laterals: tuple[float, ...] = (0.0,)  # sideways offsets (m) of a detour's whole approach and grasp, on the
                                                # primitive lattice (the rule: none)
    lift_back: float = 0.095  # TCP depth (m before the fruit) of the lift: the closed bundle's tip stays in
                              # front of the fruit (0.035 m finger reach + 0.009 m finger radius + 0.045 m fruit)
    finger_push: bool = True  # push so that each branch near the approach rests on the crest of the finger nearest
                              # its normal in the gripper's cross-section (finger_push_direction), not always up;
                              # False = the paper's push from below
    finger_push_reach: float = 0.02  # branches whose skeleton passes within this of the approach corridor (m) count
                                     # (always the nearest); 0.07 took in far ones and trapped more (session 11)
    finger_push_pass: float = 0.08  # pass offset (m) of a push that is not from below, on the branch's far side
                                    # (0.04 / 0.06 / 0.10 / 0.133 trapped more, docs/learning_signal.md)
    finger_push_max_deg: float = 30.0  # a branch's normal further than this from its finger: push from below (30 =
                                       # never: every branch has a side within 30 deg; 20 measured no better)

    push_angle_deg: float | None = None  # force the finger push's direction in the gripper's cross-section (deg, 90 =
                                         # up, i.e. the push from below); None: finger_push_direction's choice
    push_detours: bool = False  # the rigid scenes' detours push too: along the push direction, and every pass from
                                # the branches' far side sweeps (False: only passes 5 cm or more below sweep, upwards)
    lookahead: bool = True  # rehearse LOOKAHEAD_VARIANTS on a camera-less copy of the env at the episode's start and
                            # keep the one that traps least (choose_variant; ~1 s a rehearsal, 1-14 an episode, 1.35-9.6
                            # on average by scenario); False: the rule alone (sessions 11-16)
    lookahead_steps: int = 60  # a rehearsal runs until this many steps after the grasp (the fruit carried off)
    lookahead_enough: int = 3  # a rehearsal with a grasp, no harmful collision and at most this many trapped steps
                               # ends the search (issue 10's target per episode)
    place_steps: int = 220  # a rehearsal's grasp counts only with this many steps of the episode left to place the
                            # fruit (the rule's grasp to harvest: 156-213 steps, rigid, hybrid, multi_flexible seeds
                            # 0-4, bare); a later one times out (rigid scene 702, session 32: a detour the shield
                            # overrode 373 steps grasped 459 steps in; 0: every grasp counts, as before)
    near_fruit_sweeps: bool = True  # with lookahead: also rehearse NEAR_FRUIT_VARIANTS (session 28), after the others,
                                    # where no rigid branch is near the fruit; they trap less and press the closed
                                    # bundle on the fruit; False: session 18's 14 plans everywhere
    shield_forecast: bool = True  # with lookahead, driving a pipeline with its shield on, in a scene with a rigid
                                  # branch within NEAR_FRUIT_RIGID_DISTANCE of the fruit: every rehearsal runs
                                  # through a forecast of that shield (ShieldForecast: the rigid capsules and the
                                  # perceived map's rigid obstacles), the near-fruit plans included, and where none
                                  # grasps cleanly the search runs again unforecast; not in the paper (sessions 29-30:
                                  # with forecast_blind_check, hybrid through the full pipeline 9.0 -> 6.15 trapped
                                  # steps, random 1.5 -> 1.15, no rigid contact in 60 episodes, 3.4-3.9x the wall
                                  # time on hybrid and rigid; docs/expert.md "Session 30"); False: through a shield,
                                  # no near-fruit plan beside a rigid branch (session 28)
    forecast_blind_check: bool = True  # with shield_forecast: a plan that would become the best is rehearsed again
                                       # through a blind forecast (ShieldForecast seen_only: the truth only where
                                       # the perceived map has seen it), and rigid contact there counts as its own
                                       # (session 30; False: session 29's forecast alone, rigid contact in 2 of 60)
    pipeline_rehearsals: bool = True  # with shield_forecast, driving one unbatched pipeline: every rehearsal that would
                                      # run through the forecast runs through an exact copy of the pipeline instead
                                      # (PipelineCopy: its camera, detector noise, map and shield; session 31: hybrid
                                      # through the full pipeline 6.15 -> 3.25 trapped steps at 1.07x the wall time,
                                      # rigid at 0.54x; docs/expert.md "Session 31"); not in the paper. False, or a
                                      # batched pipeline: through the forecast
    pipeline_check: bool = True  # without pipeline_rehearsals, with forecast_blind_check, driving one unbatched
                                 # pipeline: a forecast grasp about to become the best runs through that copy instead
                                 # of the blind forecast, and its counts replace the forecast's; where no forecast
                                 # grasps cleanly, the plans rank again through the copy (session 31, 3.95)
    place: str = "reverse"  # how the held fruit goes to the bin: "reverse" back along the approach, through its pass
                            # waypoints to where the plan began, then to the drop point over the bin's centre
                            # (sessions 7-38); "direct" back along the axis by the larger of the lift depth (the
                            # stem breaks on the pull) and place_back, then straight to the nearest point of the
                            # bin's release box, place_margin inside it (session 39: about 2 s faster a lab harvest
                            # on the bare env, with no more entrapment; docs/expert.md "Session 39")
    place_margin: float = 0.09  # m: the direct place's release point lies this far inside the bin's release box
                                # (HarvestTask._in_bin: the fruit's centre over the bin's 0.28 m footprint, under
                                # 0.8 m); at 0.04 a clone that opened a step early, with the fruit held 2 cm off the
                                # TCP, dropped it outside the bin (docs/expert.md "Session 39")
    place_back: float = 0.2  # m: the direct place backs the fruit off along the approach axis by at least this, out of
                             # the canopy's front before it turns to the bin (0.095 trapped branches on the carry in
                             # multi_flexible: docs/expert.md "Session 39")
    replan_on_cage: bool = False  # with lookahead: the first time a branch is in the finger cage, rehearse carrying on
                                  # against every variant planned afresh from there (replay_history), keep the better
                                  # (carrying on wins a tie); not in the paper

    def __post_init__(self):
        if self.push_angle_deg is not None and not (isinstance(self.push_angle_deg, (int, float))
                                                    and math.isfinite(self.push_angle_deg)):
            raise ValueError(f"push_angle_deg must be a finite angle in degrees or None, got {self.push_angle_deg!r}")
        if not isinstance(self.lookahead_steps, int) or isinstance(self.lookahead_steps, bool) \
                or self.lookahead_steps < 1:
            raise ValueError(f"lookahead_steps must be a positive int, got {self.lookahead_steps!r}")
        if not isinstance(self.place_steps, int) or isinstance(self.place_steps, bool) or self.place_steps < 0:
            raise ValueError(f"place_steps must be an int >= 0, got {self.place_steps!r}")
        if self.place not in PLACES:
            raise ValueError(f"place must be one of {PLACES}, got {self.place!r}")
        for name in ("place_margin", "place_back"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite distance >= 0 (m), got {v!r}")
        if not isinstance(self.lookahead_enough, int) or isinstance(self.lookahead_enough, bool) \
                or self.lookahead_enough < 0:
            raise ValueError(f"lookahead_enough must be an int >= 0, got {self.lookahead_enough!r}")

    @classmethod
    def from_mapping(cls, fields: dict) -> "ExpertConfig":
        """From parsed JSON or YAML (lists become the tuples the fields hold); an unknown field is named."""
        unknown = sorted(set(fields) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown ExpertConfig field(s) {unknown}; known: {sorted(cls.__dataclass_fields__)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})


# The plans the expert rehearses with ``lookahead=True``, the rule first (it wins a tie). Each entry overrides
# ExpertConfig fields. What each fixes (bare env, seeds 0-19; docs/expert.md, "Session 17"): every branch within 5 cm
# of the corridor pushed onto a finger (the rule takes those within 2 cm, and a second branch just beyond falls into a
# valley of the bundle); the paper's push from below; the pushes onto the two lower fingers; a higher sweep (a branch
# the 0.04 m sweep leaves between the fingers, random seed 13); the rigid scenes' detours pushing too, or shifted
# sideways (detours whose clearance fell short of rigid_margin: hybrid seeds 1, 2, 4, 13 grazed the rigid branch).
# Session 18 added pushes 30 deg to either side of each finger's crest (the fingers stand at 90, 210 and 330 deg),
# tried last: the severe entrapments left in random seeds 7 and 15 went to none at 180 and 240 deg, and
# multi_flexible seeds 4 and 6 trapped 17 -> 10 and 18 -> 14 steps at 0 and 300 deg.
# Session 28's NEAR_FRUIT_VARIANTS (ExpertConfig.near_fruit_sweeps, on by default) are tried after those: the sweep
# 2-4 cm nearer the fruit (lift_back 0.055-0.075 instead of 0.095), so the fingers open there and the straight-in
# with them open is shorter, and a branch the sweep laid on the bundle has less of the approach to slip into a finger
# gap (the entrapment left was the opening and the straight-in). The price: the closed bundle presses on the fruit,
# still on its stem, as it rises there (up to ~16 mm; benchmarks/expert_success.py counts it; docs/expert.md "Session
# 28"). Chosen greedily from a scan of 40 such plans on the 25 multi_flexible and hybrid scenes of seeds 0-19 that
# trapped more than 3 steps (multi_flexible seeds 1 and 15: 10 and 9 -> 0). Through a shield they are not rehearsed
# where a rigid branch passes within NEAR_FRUIT_RIGID_DISTANCE of the fruit (hybrid's, 8-14 cm from it): there the
# shield, which a rehearsal on the bare copy does not have, blocked four of them through the full pipeline, and the
# re-plans trapped 20-157 steps (hybrid seeds 4, 14, 15, 17; a 2.5 cm rigid margin instead made seed 0 trap 462).
# The bare env has no shield, so since session 29 they are rehearsed beside rigid branches there; through a shield,
# ExpertConfig.shield_forecast (session 29; on by default since session 30) rehearses them there, with every other
# plan, through a forecast of that shield (pushavoid_trl.modules.shield_forecast). Session 32 appended the detour
# pushing at 330 deg with the sweep 3 cm nearer the fruit: of benchmarks/plan_sweep.py's 315 plans it grasps with
# none trapped on hybrid seeds 0 and 1, where the best of the others trapped 9 and 11 steps (docs/expert.md
# "Session 32").
LOOKAHEAD_VARIANTS: tuple[dict, ...] = (
    {},
    {"finger_push_reach": 0.05},
    {"finger_push": False},
    {"push_angle_deg": 330.0},
    {"push_angle_deg": 210.0},
    {"sweep_overshoot": 0.06},
    {"push_detours": True},
    {"grasp_laterals": (0.0, -0.01, 0.01, -0.02, 0.02)},
    {"push_angle_deg": 180.0},
    {"push_angle_deg": 240.0},
    {"push_angle_deg": 0.0},
    {"push_angle_deg": 60.0},
    {"push_angle_deg": 300.0},
    {"push_angle_deg": 120.0},
)
NEAR_FRUIT_VARIANTS: tuple[dict, ...] = (
    {"lift_back": 0.055},
    {"lift_back": 0.055, "push_angle_deg": 330.0},
    {"lift_back": 0.075, "finger_push_reach": 0.05},
    {"lift_back": 0.055, "push_detours": True},
    {"lift_back": 0.055, "push_angle_deg": 120.0},
    {"lift_back": 0.065, "push_angle_deg": 0.0},
    {"lift_back": 0.055, "sweep_overshoot": 0.06},
    {"lift_back": 0.065, "push_angle_deg": 330.0, "push_detours": True},
)
NEAR_FRUIT_RIGID_DISTANCE = 0.15  # m: through an unforecast shield, no near-fruit plan where a rigid branch's surface is
                                  # nearer the fruit's centre


PIPELINE_COUNTS = ("grasped", "entrapment", "severe", "rigid", "steps", "pruned")  # what a pipeline check replaces

# What an expert's plan and progress through it consist of (plan, act): copied onto a clone on the rehearsal copy
# to rehearse carrying on (rehearse_carrying_on), besides ``_scene``, the episode's Scene object the copy replays.
PLAN_STATE = ("_last_phase", "plan_info", "waypoints", "_h", "_grasp_offset", "_retreat", "_wp", "_replans",
              "_excluded", "_recover", "_grip_hist", "_wp_steps", "_open_tries", "_best", "_since_best", "_closes",
              "_place", "_planned", "_cage_replanned")


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else v


def approach_frame(fruit: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fruit's approach frame (h, lat, z): h the horizontal ray from the arm's base through the fruit (the
    RPPR arm's only approach line), lat = z x h, z up."""
    h = _unit(np.array([fruit[0], fruit[1], 0.0]))
    z = np.array([0.0, 0.0, 1.0])
    return h, np.cross(z, h), z


FINGER_ANGLES_DEG = tuple(math.degrees(a) % 360.0 for a in FINGER_ANGLES)  # in the gripper's (lat, z) cross-section


def cross_section_direction(angle_deg: float, lat: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The unit direction at ``angle_deg`` in the gripper's (lat, z) cross-section (90 = up)."""
    return math.cos(math.radians(angle_deg)) * lat + math.sin(math.radians(angle_deg)) * z


def _angle_between(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def finger_push_direction(directions: np.ndarray, fruit: np.ndarray,
                          max_misalignment_deg: float = 30.0) -> tuple[np.ndarray, float] | None:
    """The push direction (unit, in the gripper's cross-section) and its angle (deg) that leaves every branch of
    ``directions`` (K, 3) on the crest of a finger, or None where a branch lies too far from every finger's.

    Seen along the approach, a closed three-finger bundle is a trefoil whose valleys are the gaps the fingers open
    into. A branch pressed onto it rests in a valley unless its normal (in that cross-section, pointing from the
    gripper's axis to the branch) points at a finger's crest; opening then spreads the two fingers beside it and
    the branch falls into the cage (session 11: after the push from below, the branch's normal pointed within 20
    deg of a valley in 8 of 10 ``single_flexible`` episodes, and all 8 were entrapped). A straight branch that
    rests on the crest of the finger nearest its normal stays outside the open cage: within 30 deg of the finger,
    its distance to the axis is at least 60 cos 30 + 9 = 61 mm, the cage's radius 48 mm. Each branch has one side
    whose normal lies within 30 deg of a finger (the fingers are 120 deg apart, the valleys between them); the
    bundle pushes from the other side: along that finger for one branch, along the mean of the sides for
    several. None (push from below) when a branch's side lies more than ``max_misalignment_deg`` off its finger,
    or two sides are more than 150 deg apart (no single push reaches both)."""
    h, lat, z = approach_frame(fruit)
    sides = []
    for d in np.atleast_2d(directions):
        d_lat, d_z = float(d @ lat), float(d @ z)
        if math.hypot(d_lat, d_z) < 1e-3:  # along the approach: no cross-section direction
            continue
        normal = math.degrees(math.atan2(d_z, d_lat)) + 90.0
        miss, side, finger = min((min(_angle_between(normal + flip, f) for f in FINGER_ANGLES_DEG),
                                  (normal + flip) % 360.0,
                                  min(FINGER_ANGLES_DEG, key=lambda f: _angle_between(normal + flip, f)))
                                 for flip in (0.0, 180.0))
        if miss > max_misalignment_deg:
            return None
        sides.append((side, finger))
    if not sides:
        return None
    if len(sides) == 1:
        angle = sides[0][1]
    else:
        if max(_angle_between(a[0], b[0]) for a in sides for b in sides) > 150.0:
            return None
        v = np.sum([[math.cos(math.radians(a)), math.sin(math.radians(a))] for a, _ in sides], axis=0)
        angle = math.degrees(math.atan2(v[1], v[0]))
    return cross_section_direction(angle, lat, z), angle


def preference_vector(index: torch.Tensor, n: int = 8) -> torch.Tensor:
    """+1 for the chosen primitive, -1 elsewhere (shape (..., n), float32)."""
    return torch.nn.functional.one_hot(index.long(), n).float() * 2.0 - 1.0


def release_point(p: np.ndarray, bin_half: np.ndarray, margin: float) -> np.ndarray:
    """The point of the bin's release box nearest ``p``, ``margin`` inside its footprint (the centre at most), at
    ``p``'s height clamped to PLACE_HEIGHTS: where a direct place opens the gripper (the expert's, and
    ``direct_place.DirectPlace``'s)."""
    half = np.maximum(np.asarray(bin_half, dtype=np.float64)[:2] - margin, 0.0)
    xy = np.clip(p[:2], BIN_POS[:2] - half, BIN_POS[:2] + half)
    return np.array([xy[0], xy[1], BIN_POS[2] + float(np.clip(p[2] - BIN_POS[2], *PLACE_HEIGHTS))])


def greedy_primitive(error: np.ndarray) -> int:
    """The Cartesian primitive along ``error``'s largest axis (+x, -x, +y, -y, +z, -z are 0-5)."""
    axis = int(np.argmax(np.abs(error)))
    return axis * 2 + int(error[axis] < 0)


MOTION_SCALE = 0.8  # graded motion preferences lie in [-0.8, 0.8]: below the chosen primitive's +1


def graded_preference(index: int, error: np.ndarray | None, n: int = 8) -> torch.Tensor:
    """The expert's ranking of the primitives (float32 (n,)): +1 for its choice; each other Cartesian
    primitive ``k`` gets ``MOTION_SCALE * (|e| - |e - STEP d_k|) / STEP``, how far one step along it advances
    the current target (``error`` = target - TCP), so that a shield that masks the first choice executes the
    next-best move; the gripper primitives it did not choose get -1 (they do not advance a motion). With no
    motion target (``error`` None) every other entry is -1 and the shield breaks the tie by margin."""
    pref = torch.full((n,), -1.0)
    if error is not None:
        e = torch.as_tensor(np.asarray(error, dtype=np.float64))
        step = PRIMITIVE_DIRECTIONS[:OPEN].double() * STEP
        gain = (e.norm() - (e[None] - step).norm(dim=-1)) / STEP
        pref[:OPEN] = (MOTION_SCALE * gain.clamp(-1.0, 1.0)).float()
    pref[int(index)] = 1.0
    return pref


class PushAndGraspExpert(TensorDictModuleBase):
    """Privileged push-and-grasp demonstrator for one (unbatched) :class:`OrchardEnv`.

    Args:
        env: the raw orchard env (possibly the base env of a ``TransformedEnv``); read for privileged geometry.
        action_key: where the primitive index goes (``"action"`` for the raw env).
        pref_key: where the graded preference vector (+1 chosen, the rest ranked) goes; e.g. ``"expert_action"``, or
            ``"action"`` with ``action_key="expert_index"`` when the env expects the preference vector.
        config: :class:`ExpertConfig`.
    """

    in_keys = [("arm", "ee_pos"), ("info", "fruit_pos"), ("task", "phase"), ("gripper", "state")]

    def __init__(self, env, action_key="action", pref_key="expert_action", config: ExpertConfig | None = None):
        super().__init__()
        if action_key == pref_key:
            raise ValueError(f"action_key and pref_key must differ, both are {action_key!r}")
        self.env = env
        self.action_key = action_key
        self.pref_key = pref_key
        self.out_keys = [action_key, pref_key]
        self.cfg = self._base_cfg = config or ExpertConfig()
        self._rehearsal_env = None  # the camera-less copy of the env that lookahead rehearses on (built on first use)
        self.rehearsals: list[dict] = []  # this episode's rehearsal outcomes, one per variant tried (lookahead)
        # how this episode's rehearsals run after its forecast search found no clean grasp (choose_variant): None
        # (it did, or no search yet), "exact" (beside the rigid branch, through the pipeline's copy) or "unforecast"
        # (no copy: without the forecast, as session 28 did)
        self._fallback: str | None = None
        self.kin = ArmKinematics()
        p0 = self.kin.ee_pose(torch.zeros(4))[:3, 3].double().numpy()
        self._tcp_radial0, self._tcp_z0 = float(p0[0]), float(p0[2])  # TCP at q = 0 (yaw 0, lift 0, reach 0)
        self._scene = None  # the episode's Scene object (held, so a new episode is a new object)
        self._last_phase: int | None = None  # the task phase the last action was chosen in (``stage``)
        self.plan_info: dict = {}
        self._bind_shield(pipeline_shield(env))

    def _bind_shield(self, found: tuple | None) -> None:
        """The pipeline shield the expert drives through (:func:`pipeline_shield`; None: the bare env, or the shield
        off), built into a forecast only when ``shield_forecast`` asks for one."""
        #: whether a shield stands between this expert and the env
        self.shielded = found is not None
        #: the forecast the rehearsals beside rigid branches run through (None: unshielded, or shield_forecast off)
        on = found is not None and self._base_cfg.shield_forecast
        self.forecast = ShieldForecast(*found) if on else None
        #: the same shield as blind as the pipeline's at the rehearsal's start (forecast_blind_check), or None
        self.blind_forecast = ShieldForecast(*found, seen_only=True) \
            if on and self._base_cfg.forecast_blind_check else None
        #: the exact copy of the pipeline that checks a plan in the blind forecast's stead (pipeline_check), or None
        cfg = self._base_cfg
        exact = on and (cfg.pipeline_rehearsals or (cfg.forecast_blind_check and cfg.pipeline_check))
        self.pipeline_copy = PipelineCopy(self.env, self._camera_copy) if exact and supports_copy(self.env) else None
        self._td: TensorDictBase | None = None  # the pipeline's tensordict this step (forward), where the copy starts

    # ------------------------------------------------------------------------------ privileged geometry
    @property
    def _task(self):
        return orchard_base(self.env).task

    @property
    def _physics(self):
        return orchard_base(self.env).physics

    def branch_skeletons(self) -> list[np.ndarray]:
        """Live skeleton of each active flexible branch: (7, 3) polyline of its capsule axes."""
        task, physics = self._task, self._physics
        out = []
        for i in range(len(task.scene.flexible)):
            pts = []
            for s, g in enumerate(task.tree.flex_geoms[i]):
                b = physics.bind(g)
                axis = b.xmat.reshape(3, 3)[:, 2]
                half = float(b.size[1])
                if s == 0:
                    pts.append(b.xpos - axis * half)
                pts.append(b.xpos + axis * half)
            out.append(np.array(pts))
        return out

    def rigid_capsules(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(a, b, radius) of the trunk, the rigid branches and the neighbour trunks."""
        scene = self._task.scene
        a = [scene.trunk]
        b = [scene.trunk + np.array([0.0, 0.0, sc.TREE_HEIGHT])]
        r = [sc.TRUNK_RADIUS]
        for rb in scene.rigid:
            a.append(rb.start), b.append(rb.end), r.append(rb.radius)
        for nb in scene.neighbours:
            a.append(nb), b.append(nb + np.array([0.0, 0.0, sc.TREE_HEIGHT])), r.append(sc.TRUNK_RADIUS)
        return np.array(a), np.array(b), np.array(r)

    def joint_config(self, p: np.ndarray) -> np.ndarray:
        """Closed-form joint configuration (..., 4) with the TCP at ``p`` (..., 3): the RPPR arm keeps its
        wrist roll at 0, so a Cartesian path has exactly one configuration path."""
        yaw = np.arctan2(p[..., 1], p[..., 0])
        lift = p[..., 2] - self._tcp_z0
        reach = np.hypot(p[..., 0], p[..., 1]) - self._tcp_radial0
        return np.stack([yaw, lift, reach, np.zeros_like(yaw)], -1)

    def path_clearance(self, points: np.ndarray, closure: np.ndarray) -> np.ndarray:
        """Signed clearance (m) of the robot's bounding capsules to rigid geometry at each path point (N,)."""
        q = torch.as_tensor(self.joint_config(points), dtype=torch.float32)
        a, b, rad = self.kin.capsules(q, torch.as_tensor(closure, dtype=torch.float32))
        a, b, rad = a.double().numpy(), b.double().numpy(), rad.double().numpy()  # (N, C, 3), (C,)
        ra, rb_, rr = self.rigid_capsules()
        _, _, d = closest_segment_points(a[:, :, None], b[:, :, None], ra[None, None], rb_[None, None])
        return (d - rad[None, :, None] - rr[None, None]).min(axis=(1, 2))

    # --------------------------------------------------------------------------------------- planning
    def guide(self, fruit: np.ndarray) -> dict:
        """Key points, baseline, XOZ normal and guide point of the two flexible branches nearest the
        approach corridor (empty dict when there is no flexible branch)."""
        h, lat, z = approach_frame(fruit)
        skel = self.branch_skeletons()
        if not skel:
            return {}
        ray0 = fruit - h * (sc.OBSERVATION_STANDOFF)
        ray1 = fruit - h * self._task.scene.fruit_radius
        scored = []
        for i, pts in enumerate(skel):
            s, t, d = closest_segment_points(pts[:-1], pts[1:], ray0[None], ray1[None])
            j = int(np.argmin(d))
            key = pts[j] + s[j] * (pts[j + 1] - pts[j])
            scored.append((float(d[j]), i, key, _unit(pts[j + 1] - pts[j])))
        scored.sort(key=lambda x: x[0])
        chosen = scored[:2]
        keys = np.array([c[2] for c in chosen])
        if len(chosen) == 2 and np.linalg.norm(keys[1] - keys[0]) > 0.02:
            baseline = _unit(keys[1] - keys[0])
        else:
            baseline = chosen[0][3]
        bh, bz = float(baseline @ h), float(baseline @ z)
        if math.hypot(bh, bz) < 1e-3:  # baseline along the lateral axis: its XOZ normal is vertical
            nh, nz = 0.0, 1.0
        else:
            nh, nz = -bz, bh
            if nz < 0 or (nz == 0 and nh > 0):
                nh, nz = -nh, -nz
            norm = math.hypot(nh, nz)
            nh, nz = nh / norm, nz / norm
        normal = nh * h + nz * z
        k_mean = keys.mean(0)
        radius = max(self._task.scene.flexible[c[1]].radius for c in chosen)
        guide = k_mean + normal * (PALM_RADIUS + radius + self.cfg.guide_margin)
        near = [c[3] for c in scored if c[0] < self.cfg.finger_push_reach] or [scored[0][3]]
        return {"branches": [c[1] for c in chosen], "distances": [c[0] for c in chosen], "keys": keys,
                "near_directions": np.array(near), "baseline": baseline, "normal": normal, "key": k_mean,
                "guide": guide}

    def _candidate(self, tcp, fruit, e_pass, d_rise, e_final, overshoot, e_lat=0.0, push=None):
        """One approach polyline: (points (K, 3), gripper per leg, labels) and its retreat. ``push`` (unit, in the
        cross-section) is the direction the pass offset ``e_pass`` and the sweep's overshoot are taken along;
        None: up (the push from below). ``e_lat`` shifts the whole approach sideways (the grasp included)."""
        h, lat, z = approach_frame(fruit)
        up = z if push is None else push
        a = self.cfg.pregrasp_scale * PAPER_PREGRASP_OFFSET[0]
        fruit = fruit + e_lat * lat
        pts = [tcp + e_pass * up + e_lat * lat, fruit - a * h + e_pass * up, fruit - d_rise * h + e_pass * up]
        grip = ["closed", "closed", "closed"]
        labels = ["descend", "pregrasp", "under" if e_pass < 0 else "pass"]
        if push is None:
            top = fruit - d_rise * h + (e_final + overshoot) * z
        else:
            top = fruit - d_rise * h + e_final * z + overshoot * push
        if overshoot > 0 and not (e_pass < 0 and self.cfg.open_below):
            pts.append(top)
            grip.append("closed")
            labels.append("sweep")
        if e_pass < 0 and self.cfg.open_below:
            # open under the branches, then rise open: the top finger, the gripper's highest point, lifts them
            pts.append(pts[-1])
            grip.append("open")
            labels.append("open")
            if overshoot > 0:
                pts.append(top)
                grip.append("open")
                labels.append("sweep")
            pts.append(fruit - d_rise * h + e_final * z)
            grip.append("open")
            labels.append("axis")
        elif overshoot > 0 and self.cfg.open_at_sweep:
            pts.append(pts[-1])  # open under the lifted branch, then settle onto the axis open
            grip.append("open")
            labels.append("open")
            pts.append(fruit - d_rise * h + e_final * z)
            grip.append("open")
            labels.append("axis")
        else:
            pts.append(fruit - d_rise * h + e_final * z)
            grip.append("closed")
            labels.append("axis")
            pts.append(pts[-1])
            grip.append("open")
            labels.append("open")
        grasp = fruit + e_final * z
        retreat = [grasp - d_rise * h, pts[2], pts[0]]
        return pts, grip, labels, grasp, retreat

    def _densify(self, pts: list, closures: list, step: float = 0.005):
        out, cl = [], []
        for p0, p1, c in zip(pts[:-1], pts[1:], closures):
            n = max(int(np.ceil(np.linalg.norm(p1 - p0) / step)), 1)
            t = np.linspace(0.0, 1.0, n + 1)[:, None]
            out.append(p0 + t * (p1 - p0))
            cl.append(np.full(n + 1, c))
        return np.concatenate(out), np.concatenate(cl)

    def plan(self, tcp: np.ndarray, fruit: np.ndarray) -> None:
        """Choose the approach: the push-from-below path when it keeps clear of rigid geometry, else the
        least-deviating detour that does (or, when none does, the one with the largest clearance)."""
        cfg = self.cfg
        h, lat, z = approach_frame(fruit)
        self._h = h
        b = cfg.pregrasp_scale * PAPER_PREGRASP_OFFSET[1]
        g = self.guide(fruit)
        self.plan_info = dict(g)
        over = cfg.sweep_overshoot
        if g and cfg.guide_sweep:  # rise to the guide point's height above the approach axis
            over = float(np.clip((g["guide"] - fruit) @ z, cfg.sweep_overshoot, 0.09))
        default = (-b, cfg.lift_back, 0.0, over, 0.0)
        push = None
        if g and cfg.finger_push:
            if cfg.push_angle_deg is not None:
                angle = float(cfg.push_angle_deg) % 360.0
                found = (cross_section_direction(angle, lat, z), angle)
            else:
                found = finger_push_direction(g["near_directions"], fruit, cfg.finger_push_max_deg)
            if found is not None:
                push = found[0]
                self.plan_info.update(push=found[0], push_angle_deg=found[1])
                if abs(found[1] - 90.0) > 1e-6:  # a push from the side passes the branch closer than below it
                    default = (-cfg.finger_push_pass, cfg.lift_back, 0.0, over, 0.0)
        cands = [default]
        for e_lat in cfg.grasp_laterals:
            for e_final in cfg.grasp_heights:
                for e_pass in (-b, -0.10, -0.07, -0.05, -0.03, 0.0, 0.03, 0.05, 0.07, 0.10, 0.13):
                    for d_rise in (cfg.lift_back, cfg.lift_back + 0.03):
                        sweeps = e_pass <= -0.05 or (cfg.push_detours and e_pass < 0)
                        cands.append((e_pass, d_rise, e_final, over if sweeps else 0.0, e_lat))
        all_pts, all_cl, spans = [], [], []
        built = []
        cands = [c for c in cands if (round(c[0], 3), round(c[2], 3), round(c[4], 3)) not in self._excluded] or cands
        for c in cands:
            # the default push along its finger; the detours (rigid scenes) pass below or above as before
            pts, grip, labels, grasp, retreat = self._candidate(
                tcp, fruit, *c, push=push if (c is default or cfg.push_detours) else None)
            closures = [1.0 if gr == "closed" else 0.0 for gr in grip[1:]] + [0.0]
            path = [tcp] + pts + [grasp]
            p_app, c_app = self._densify(path, [1.0] + closures)
            p_ret, c_ret = self._densify([grasp] + retreat, [0.25] * len(retreat))
            p = np.concatenate([p_app, p_ret])
            spans.append((sum(len(x) for x in all_pts), len(p)))
            all_pts.append(p)
            all_cl.append(np.concatenate([c_app, c_ret]))
            built.append((pts, grip, labels, grasp, retreat))
        clear = self.path_clearance(np.concatenate(all_pts), np.concatenate(all_cl))
        mins = np.array([clear[o:o + n].min() for o, n in spans])
        cost = np.array([2 * abs(c[2]) + 2 * abs(c[4]) + abs(c[0] - default[0]) + 0.1 * abs(default[1] - c[1])
                         for c in cands])
        ok = mins >= cfg.rigid_margin
        best = int(np.argmin(np.where(ok, cost, np.inf))) if ok.any() else int(np.argmax(mins))
        pts, grip, labels, grasp, retreat = built[best]
        self.waypoints = list(zip(pts, grip, labels))
        self._grasp_offset = grasp - fruit
        self._retreat = retreat
        self.plan_info.update(candidate=dict(zip(("e_pass", "d_rise", "e_final", "overshoot", "e_lat"), cands[best])),
                              clearance=float(mins[best]), feasible=bool(ok[best]), pregrasp=pts[1])

    # ------------------------------------------------------------------------------------- lookahead
    def _copy_options(self) -> dict:
        """``make_orchard_env`` keywords for a copy of this env: its scenario, step limit and task settings."""
        task = self._task
        return dict(scenario=task.scenario, max_steps=self._episode_limit(),
                    control_timestep=task.control_timestep, physics_timestep=task.physics_timestep,
                    grasp_radius=task.grasp_radius, stem_break_force=task.stem_break_force,
                    stem_break_distance=task.stem_break_distance, pregrasp_standoff=task.pregrasp_standoff,
                    closed_severity=task.closed_severity,
                    severe_entrapment_s=task.severe_entrapment_steps * task.control_timestep)

    def _rehearsal(self):
        """The camera-less composer env, with this env's task settings, that the lookahead rehearses on."""
        if self._rehearsal_env is None:
            self._rehearsal_env = make_orchard_env(render_camera=False, **self._copy_options())._env
        return self._rehearsal_env

    def _camera_copy(self):
        """A copy of this env with its camera (:class:`PipelineCopy`'s base): what the pipeline's transforms read."""
        camera = self._task.camera
        return make_orchard_env(camera_width=camera.width, camera_height=camera.height,
                                camera_backend=camera.backend, camera_pitch_deg=camera.pitch_deg,
                                render_camera=self._task.render_camera,
                                cage_geometry="info/cage_geometry" in self._task.task_observables,
                                **self._copy_options())

    def _episode_limit(self) -> int:
        """The real episode's step limit (its composer env's time limit): no rehearsal need look further."""
        env = getattr(orchard_base(self.env), "_env", None)  # an OrchardEnv's composer env
        if not isinstance(env, composer.Environment):  # not an orchard env underneath: the orchard's default
            return MAX_STEPS
        limit = env._time_limit  # composer keeps it private; make_orchard_env sets (max_steps - 0.5) control steps
        return max(1, round(limit / env.task.control_timestep + 0.5)) if math.isfinite(limit) else MAX_STEPS

    def _steps_left(self) -> int:
        """Steps of the real episode still to run: what a rehearsal from the current state can use."""
        return self._episode_limit() - len(self._task.executed_actions)

    def replay_history(self) -> dict:
        """Bring the camera-less copy to the real env's current state and return the copy's observation there: replay
        the episode's scene, then the primitives it has executed so far (``HarvestTask.executed_actions``, after any
        shield), one step each. The physics is determined by the scene and those primitives, so the copy's joint
        positions and velocities must then equal the real env's; a copy that does not (a physics that is not
        deterministic, a batched env's IK rounding differently) is an error that names the step count and the
        largest difference, never a silently wrong forecast."""
        return replay_episode(self._rehearsal(), orchard_base(self.env)._env).observation

    def rehearse(self, overrides: dict, worst: tuple | None = None, blind: bool = False) -> dict:
        """This episode's plan under ``overrides`` (ExpertConfig fields), run on the camera-less copy of the env from
        the env's current state (:meth:`replay_history`: the episode's first state at its first step, the state a
        learner left at a hand-over) until ``lookahead_steps`` after the grasp: whether it grasped, and its
        entrapment, severe-entrapment and rigid-contact steps from here on. A rehearsal is a forecast, exact for the
        bare env, approximate where a shield or perception stands between the expert and the env.
        ``worst``: a :meth:`_rehearsal_cost` to beat; the rehearsal stops (``"pruned": True``) once it cannot.
        Where :meth:`forecasts` says so, every step goes through :attr:`forecast`, the pipeline shield's choice
        (``blind``: through :attr:`blind_forecast`), or with ``pipeline_rehearsals`` through the pipeline's exact copy
        (:meth:`rehearse_through_pipeline`)."""
        exact = self._base_cfg.pipeline_rehearsals or self._fallback == "exact"
        if not blind and exact and self.forecasts(overrides) and self._copyable():
            return self.rehearse_through_pipeline(overrides, worst)
        obs = self.replay_history()
        expert = PushAndGraspExpert(self._rehearsal(), config=dataclasses.replace(self._base_cfg, lookahead=False,
                                                                                  **overrides))
        forecast = (self.blind_forecast if blind else self.forecast) if self.forecasts(overrides) else None
        return self._drive_rehearsal(expert, obs, {"variant": dict(overrides), "blind": blind}, worst, forecast)

    def rehearse_carrying_on(self, worst: tuple | None = None) -> dict:
        """As :meth:`rehearse`, but the copy goes on with this expert's current plan and progress (a clone of its
        state, its lookahead off) instead of planning afresh: what happens if it does not re-plan."""
        obs = self.replay_history()
        clone = PushAndGraspExpert(self._rehearsal(), config=dataclasses.replace(self.cfg, lookahead=False))
        for name in PLAN_STATE:
            setattr(clone, name, copy.deepcopy(getattr(self, name)))
        clone._scene = self._scene  # the very object the copy replays: a new one would read as a new episode
        return self._drive_rehearsal(clone, obs, {"variant": None}, worst)

    def _drive_rehearsal(self, expert: "PushAndGraspExpert", obs: dict, out: dict, worst: tuple | None,
                         forecast: ShieldForecast | None = None) -> dict:
        """Step the replayed copy, from its observation ``obs``, with ``expert`` (its choices through ``forecast``, if
        given) until ``lookahead_steps`` after the grasp (or the episode's end, or ``worst`` beaten): the counts of
        :meth:`rehearse`."""
        env = self._rehearsal()
        if forecast is not None:
            forecast.begin(env.physics, env.task.geom_classes)
            out["overridden"] = 0  # steps on which the forecast shield executed another primitive

        def step() -> tuple[Callable[[str], bool], bool]:
            nonlocal obs
            expert._last_err = None
            a = expert.act(obs["arm/ee_pos"].astype(np.float64), obs["info/fruit_pos"].astype(np.float64),
                           int(obs["task/phase"].reshape(())), float(obs["arm/gripper/state"].reshape(())))
            if forecast is not None:
                chosen = forecast(obs, a, graded_preference(a, expert._last_err if a < OPEN else None))
                out["overridden"] += int(chosen != a)
                a = chosen
            ts = env.step(np.array(a, dtype=np.int64))
            obs = ts.observation
            return (lambda key: bool(obs[f"info/{key}"].any())), ts.last()

        return self._run_rehearsal(step, out, worst)

    def _run_rehearsal(self, step: Callable[[], tuple[Callable[[str], bool], bool]], out: dict,
                       worst: tuple | None) -> dict:
        """The rehearsals' one loop: ``step()`` runs one step of the copy and returns ``(flag, done)``, ``flag(key)``
        that step's ``info/<key>``. Counts the grasp, the entrapment, severe-entrapment and rigid-contact steps into
        ``out`` until ``lookahead_steps`` after the grasp, the episode's end, or ``worst`` beaten (``"pruned"``)."""
        out.update({"grasped": False, "entrapment": 0, "severe": 0, "rigid": 0, "steps": 0, "pruned": False})
        after_grasp = 0
        # a grasp with too few steps left to place the fruit is no grasp: the episode would time out holding it
        latest = self._steps_left() - self._base_cfg.place_steps
        while True:
            flag, done = step()
            out["steps"] += 1
            for name, key in (("entrapment", "entrapment"), ("severe", "severe_entrapment"),
                              ("rigid", "rigid_contact")):
                out[name] += int(flag(key))
            if flag("grasped"):
                if after_grasp == 0:  # the first grasped step decides whether the grasp counts
                    out["late_grasp"] = out["steps"] > latest
                    out["grasped"] = not out["late_grasp"]
                after_grasp += 1
            if done or after_grasp >= self._base_cfg.lookahead_steps:
                return out
            if worst is not None and not worst[0] and self._rehearsal_cost(out)[1:4] > worst[1:4]:
                out["pruned"] = True  # already worse than the best so far, which grasped, in all but the grasp
                return out

    @staticmethod
    def _rigid_steps(r: dict) -> int:
        """A rehearsal's rigid-contact steps, those of its blind check (:meth:`_check_blind`) included."""
        return r["rigid"] + r.get("blind_rigid", 0)

    @classmethod
    def _rehearsal_cost(cls, r: dict) -> tuple:
        """Lexicographic: a grasp first, then no rigid contact (nor in its blind check), then the fewest severe and
        the fewest trapped steps."""
        rigid = cls._rigid_steps(r)
        return (not r["grasped"], rigid > 0, r["severe"], r["entrapment"], rigid, r["steps"])

    def _good_enough(self, r: dict) -> bool:
        """A rehearsal that ends the search: a grasp, or the whole of an episode too short for one (no variant grasps
        there either), with no rigid contact, no severe entrapment and at most ``lookahead_enough`` trapped steps.
        A rehearsal whose forecast shield overrode a step needs its grasp: there the shield, not the episode's
        length, can be what kept it from one (``rigid`` seed 14 ran 600 steps, 494 of them overridden)."""
        whole = r["grasped"] or (not r.get("overridden")
                                 and r["steps"] >= self._steps_left())
        return (whole and self._rigid_steps(r) == 0 and r["severe"] == 0
                and r["entrapment"] <= self._base_cfg.lookahead_enough)

    def variants(self) -> tuple[dict, ...]:
        """The plans the lookahead rehearses, in order: LOOKAHEAD_VARIANTS, then NEAR_FRUIT_VARIANTS if asked for,
        except through a shield that the rehearsals do not forecast (``shield_forecast`` off) in a scene with a
        rigid branch within NEAR_FRUIT_RIGID_DISTANCE of the fruit: there the shield blocked them (session 28)."""
        blind = self.shielded and (self.forecast is None or self._fallback == "unforecast")
        near = self._base_cfg.near_fruit_sweeps and not (
            blind and self.rigid_distance_to_fruit() < NEAR_FRUIT_RIGID_DISTANCE)
        return LOOKAHEAD_VARIANTS + (NEAR_FRUIT_VARIANTS if near else ())

    def forecasts(self, overrides: dict) -> bool:
        """Whether the rehearsal of ``overrides`` goes through the shield's forecast: in a scene with a rigid branch
        beside the fruit, where the shield steers the expert off its bare plans (session 28: it blocked the
        near-fruit ones). Every plan is forecast there, so that they compare on equal terms; elsewhere they rehearse
        on the bare copy, as before, at a third of the cost."""
        return (self.forecast is not None and self._fallback != "unforecast"
                and self.rigid_distance_to_fruit() < NEAR_FRUIT_RIGID_DISTANCE)

    def rigid_distance_to_fruit(self) -> float:
        """Distance (m) from the fruit's centre to the nearest rigid branch's surface in this episode's scene (inf
        without one or before the first reset); the trunks are not counted."""
        scene = self._task.scene
        if scene is None or not scene.rigid:
            return math.inf
        starts, ends = (np.array([getattr(r, k) for r in scene.rigid], float) for k in ("start", "end"))
        fruit = np.asarray(scene.fruit, float)[None]
        _, _, axis_dist = closest_segment_points(fruit, fruit, starts, ends)  # a point is a zero-length segment
        return float((axis_dist - np.array([r.radius for r in scene.rigid])).min())

    def _search_variants(self, best: dict | None, log: list[dict]) -> dict:
        """Rehearse :meth:`variants` in order against ``best`` (a rehearsal to beat, or None), appending each outcome
        to ``log``; a variant replaces the best only when strictly better (the earlier one, the rule first, wins a
        tie), and the search stops once the best is good enough (:meth:`_good_enough`). Returns the best.
        A forecast grasp that would become the best is first checked blind (:meth:`_check_blind`)."""
        def beats_best(r: dict) -> bool:
            return not r["pruned"] and (best is None or self._rehearsal_cost(r) < self._rehearsal_cost(best))

        for overrides in self.variants():
            r = self.rehearse(overrides, worst=None if best is None else self._rehearsal_cost(best))
            log.append(r)
            if beats_best(r):
                self._check_blind(r, log, worst=None if best is None else self._rehearsal_cost(best))
                if beats_best(r):  # still, with its blind contacts counted
                    best = r
            if self._good_enough(best):
                break
        return best

    def _check_blind(self, r: dict, log: list[dict], worst: tuple | None = None) -> None:
        """Check ``r``, a forecast grasp without rigid contact, before it becomes the best. The pipeline's shield sees
        at first only what its camera has seen, and its map fuses only part of that: a plan that strikes the rest
        unless the shield learns of it in time is not clean (hybrid seed 1, session 29: 4 rigid contacts behind a
        clean forecast). Through :attr:`pipeline_copy` the plan runs as the pipeline would run it, and those counts
        replace the forecast's (``r["forecast"]`` keeps them; ``worst``: a cost to beat, as for a rehearsal).
        Otherwise it runs again through :attr:`blind_forecast`, and the rigid contact there counts as
        ``r["blind_rigid"]``."""
        if (self.blind_forecast is None or "overridden" not in r or not r["grasped"] or r["rigid"]
                or r.get("through") == "pipeline"):  # a rehearsal through the pipeline's copy needs no check
            return
        if self._base_cfg.pipeline_check and self._copyable():
            check = self.rehearse_through_pipeline(r["variant"], worst=worst)
            log.append(check)
            r["forecast"] = {k: r[k] for k in PIPELINE_COUNTS}
            r.update({k: check[k] for k in PIPELINE_COUNTS}, checked="pipeline")
            return
        check = self.rehearse(r["variant"], blind=True)
        log.append(check)
        r["blind_rigid"] = check["rigid"]

    def _copyable(self) -> bool:
        """Whether a rehearsal can run through :attr:`pipeline_copy`: there is one, and the pipeline's tensordict of
        this step (:meth:`forward`) to start it from."""
        return self.pipeline_copy is not None and self._td is not None

    def rehearse_through_pipeline(self, overrides: dict, worst: tuple | None = None) -> dict:
        """This episode's plan under ``overrides``, as :meth:`rehearse`, run from the pipeline's current step on an
        exact copy of it (:attr:`pipeline_copy`): its camera, detector noise, map and shield decide every step as
        they will in the pipeline itself, so the counts are the pipeline's, not a forecast."""
        env, td = self.pipeline_copy.start(self._td)
        expert = PushAndGraspExpert(env, action_key=self.action_key, pref_key=self.pref_key,
                                    config=dataclasses.replace(self._base_cfg, lookahead=False, shield_forecast=False,
                                                               **overrides))
        out = {"variant": dict(overrides), "through": "pipeline", "overridden": 0}
        # what the pipeline executes of the expert's choice: its graded preference where the env takes a preference
        # vector (this expert's pref_key, or a hand-over's label copied into the action), else its primitive index
        chosen = self.pref_key if env.full_action_spec[env.action_key].dtype.is_floating_point else self.action_key

        def step() -> tuple[Callable[[str], bool], bool]:
            nonlocal td
            td = expert(td)
            stepped = env.step(td.set(env.action_key, td[chosen]))
            nxt = stepped["next"]
            td = step_mdp(stepped)
            out["overridden"] += int(nxt["shield", "overridden"].any())
            return (lambda key: bool(nxt["info", key].any())), bool(nxt["done"].any())

        return self._run_rehearsal(step, out, worst)

    def choose_variant(self) -> dict:
        """Rehearse :meth:`variants` in order, stopping at the first good enough one (a grasp, or an episode limit
        too short for one; no rigid contact, no severe entrapment, at most ``lookahead_enough`` trapped steps), and
        adopt the best for this episode; returns its overrides. Where no forecast rehearsal grasps without rigid
        contact, the forecast cannot rank the plans, and the search runs again through the pipeline's exact copy
        where there is one (:meth:`rehearse_through_pipeline`), else unforecast, as without ``shield_forecast``."""
        self.rehearsals = []
        best = self._search_variants(None, self.rehearsals)
        if "overridden" in best and (not best["grasped"] or self._rigid_steps(best)) and not best.get("through"):
            # hybrid seed 2, session 31: the padded truth blocks every plan (400-494 of 600 steps overridden) that
            # the pipeline's shield lets through. Through the copy, the plans rank as they will run; the unforecast
            # search's choice runs as its copy rehearsal does, so the copy's best is no worse. Without a copy, search
            # as session 28 did (rigid seed 14, session 29: the rule won the tie and touched the branch for 7 steps)
            self._fallback = "exact" if self._copyable() else "unforecast"
            best = self._search_variants(None, self.rehearsals)
        self.cfg = dataclasses.replace(self._base_cfg, lookahead=False, **best["variant"])
        return best["variant"]

    def replan_in_cage(self, tcp: np.ndarray, fruit: np.ndarray) -> dict | None:
        """A branch is in the cage: rehearse carrying on, then the variants planned afresh from here, and re-plan with
        the best variant only if it does strictly better (``replan_on_cage``); returns its overrides or None."""
        self.cage_rehearsals = [self.rehearse_carrying_on()]
        best = self._search_variants(self.cage_rehearsals[0], self.cage_rehearsals)
        if best["variant"] is None:
            return None
        rehearsals, cage_rehearsals = self.rehearsals, self.cage_rehearsals
        fallback = self._fallback
        first_variant = self.plan_info.get("variant")
        self._reset_episode()
        self.rehearsals, self.cage_rehearsals, self._cage_replanned = rehearsals, cage_rehearsals, True
        self._fallback = fallback
        self.cfg = dataclasses.replace(self._base_cfg, lookahead=False, **best["variant"])
        self.plan(tcp, fruit)
        self._planned = True
        self.plan_info.update(variant=first_variant, cage_variant=best["variant"])
        return best["variant"]

    # --------------------------------------------------------------------------------------- control
    def _reset_episode(self):
        self._scene = self._task.scene
        self.cfg = self._base_cfg
        self.rehearsals = []
        self._wp = 0
        self._replans = 0
        self._excluded: set = set()
        self._recover = None
        self._grip_hist = []
        self._wp_steps = 0
        self._open_tries = 0
        self._best = math.inf
        self._since_best = 0
        self._closes = 0
        self._place = None
        self._planned = False
        self._cage_replanned = False
        self.cage_rehearsals: list[dict] = []
        self._fallback = None

    def start_over(self) -> None:
        """Forget this episode's plan and progress: the next action plans afresh from the state the env is in (a
        hand-over from another policy, :class:`~pushavoid_trl.modules.dagger.HandoverPolicy`)."""
        self._reset_episode()
        self._last_phase = None

    def _greedy(self, error: np.ndarray) -> int:
        """The primitive along the largest error axis; remembers the error for the preference ranking."""
        self._last_err = np.asarray(error, dtype=np.float64).copy()
        return greedy_primitive(self._last_err)

    def _gripper_to(self, want: str | None, closure: float) -> int | None:
        """The gripper command still needed for ``want``; None when there (or when the fingers are blocked,
        e.g. held by branches: no closure change over the last few steps)."""
        cmd = None
        if want == "closed" and closure < CLOSED_CLOSURE:
            cmd = CLOSE
        if want == "open" and closure > OPEN_CLOSURE:
            cmd = OPEN
        if cmd is None:
            self._grip_hist = []
            return None
        self._grip_hist.append(closure)
        if len(self._grip_hist) > self.cfg.grip_stall_steps and \
                abs(self._grip_hist[-1] - self._grip_hist[-1 - self.cfg.grip_stall_steps]) < 0.01:
            self._grip_hist = []
            return None
        return cmd

    @property
    def stage(self) -> str:
        """What the last action pursued, for diagnostics (``benchmarks/expert_success.py``): the approach
        waypoint's label (``descend``, ``pregrasp``, ``under``/``pass``, ``sweep``, ``axis``, ``open``),
        ``recover`` (backing off to replan), ``grasp`` (the final approach and the close) or ``place``."""
        if self._last_phase is None:
            return "none"
        if self._last_phase == PLACING:
            return "place"
        if self._recover:
            return "recover"
        if 0 <= self._wp < len(self.waypoints):
            return self.waypoints[self._wp][2]
        return "grasp"

    def act(self, tcp: np.ndarray, fruit: np.ndarray, phase: int, closure: float) -> int:
        cfg = self.cfg
        self._last_phase = phase
        if self._task.scene is not self._scene:
            self._reset_episode()
        if not self._planned:
            variant = self.choose_variant() if self._base_cfg.lookahead else None
            self.plan(tcp, fruit)
            if variant is not None:
                self.plan_info["variant"] = variant
            self._planned = True
        elif (self._base_cfg.lookahead and self._base_cfg.replan_on_cage and not self._cage_replanned
              and phase != PLACING and self._task.entrapment):
            self._cage_replanned = True
            if self.replan_in_cage(tcp, fruit) is not None:
                return self.act(tcp, fruit, phase, closure)
        h = self._h
        if phase == PLACING:
            if self._place is None:
                # pull the fruit back along the approach axis (the stem breaks), then fly to the bin
                d_rise = self.plan_info["candidate"]["d_rise"]
                if cfg.place == "direct":
                    clear = tcp - h * max(d_rise, cfg.place_back)
                    self._place = [clear, release_point(clear, self._task.bin.half, cfg.place_margin)]
                else:
                    # reverse of the approach: back along the axis, through the pass waypoints, to the drop point
                    drop = np.array([BIN_POS[0], BIN_POS[1], BIN_POS[2] + 0.6])
                    self._place = [tcp - h * d_rise] + list(self._retreat[1:]) + [drop]
            while self._place:
                err = self._place[0] - tcp
                if np.abs(err).max() <= cfg.tol:
                    self._place.pop(0)
                    continue
                return self._greedy(err)
            return OPEN
        if self._recover:
            err = self._recover[0] - tcp
            self._wp_steps += 1
            if np.abs(err).max() > cfg.tol and self._wp_steps < cfg.stall_steps:
                return self._greedy(err)
            self._recover = None
            self.plan(tcp, fruit)
            self._wp = -1
            self._next_wp()
            self._open_tries = 0
            self._closes = 0
        # approach waypoints
        while self._wp < len(self.waypoints):
            point, grip, _ = self.waypoints[self._wp]
            self._wp_steps += 1
            if self._wp_steps > 2 * cfg.stall_steps:  # blocked (e.g. fingers held by branches): move on
                self._next_wp()
                continue
            g = self._gripper_to(grip, closure)
            if g is not None:
                return g
            err = point - tcp
            dist = float(np.linalg.norm(err))
            if np.abs(err).max() <= cfg.tol:
                self._next_wp()
                continue
            if dist < self._best - 1e-3:
                self._best, self._since_best = dist, 0
            else:
                self._since_best += 1
                if self._since_best > cfg.stall_steps:
                    self._next_wp()
                    continue
            return self._greedy(err)
        # final: straight in to the live fruit (plus the planned height offset), then close until the grasp
        fruit_live = fruit
        fruit = fruit + self._grasp_offset
        err = fruit - tcp
        dist = float(np.linalg.norm(err))
        if dist < self._best - 1e-3:
            self._best, self._since_best = dist, 0
        elif phase != GRASPING:
            self._since_best += 1
            if self._since_best > cfg.stall_steps and self._replans < cfg.max_replans:
                # blocked on the way in (rigid geometry, a wedged branch): back off, plan another path
                self._replans += 1
                c = self.plan_info["candidate"]
                self._excluded.add((round(c["e_pass"], 3), round(c["e_final"], 3), round(c["e_lat"], 3)))
                self._recover = [tcp - h * cfg.recover_back]
                return self.act(tcp, fruit_live, phase, closure)
        if np.abs(err).max() <= cfg.tol or (phase == GRASPING and np.linalg.norm(err) < 0.02):
            self._closes += 1
            if self._closes > cfg.max_close_steps:
                self._closes = 0
                return OPEN
            return CLOSE
        if closure > OPEN_CLOSURE and self._open_tries < cfg.grip_stall_steps:
            self._open_tries += 1
            return OPEN
        # keep on the approach axis first, then advance
        ahead = float((fruit - tcp) @ h)
        on_axis = fruit - h * max(ahead, 0.0)
        drift = on_axis - tcp
        if np.abs(drift).max() > cfg.tol:
            return self._greedy(drift)
        return self._greedy(err)

    def _next_wp(self):
        self._wp += 1
        self._wp_steps = 0
        self._best = math.inf
        self._since_best = 0

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_size.numel() != 1:
            raise ValueError(f"PushAndGraspExpert drives one env; got batch size {tuple(td.batch_size)}")
        tcp = td["arm", "ee_pos"].reshape(3).double().numpy()
        fruit = td["info", "fruit_pos"].reshape(3).double().numpy()
        phase = int(td["task", "phase"].reshape(()))
        closure = float(td["gripper", "state"].reshape(()))
        self._last_err = None
        self._td = td
        for forecast in filter(None, (self.forecast, self.blind_forecast)):
            forecast.observe(td.reshape(()))  # the perceived map a rehearsal from here forecasts the shield on
        a = self.act(tcp, fruit, phase, closure)
        err = self._last_err if a < OPEN else None
        index = torch.tensor(a, dtype=torch.int64).reshape(td.batch_size)
        td.set(self.action_key, index)
        td.set(self.pref_key, graded_preference(a, err).reshape(*td.batch_size, 8))
        return td


def _sub_envs(env) -> list | None:
    """The per-env orchard envs under a batched pipeline (``make_env(..., num_envs=N)``), or None."""
    e = orchard_base(env)
    return list(e.envs) if isinstance(e, BatchedOrchardEnv) else None


class BatchedExpert(TensorDictModuleBase):
    """One :class:`PushAndGraspExpert` per env of a batched pipeline (``pushavoid_trl.make_env(..., num_envs=N)``).

    The expert is stateful (its plan, waypoint and wait counters) and reads each env's privileged physics, so
    env ``i`` gets its own expert, bound to the ``i``-th orchard env, and row ``i`` of the batch goes to it.
    Each expert notices its env's partial reset itself (a new scene object), so episodes may end and start
    independently. Only the expert's four in-keys are sliced per env, not the map.
    """

    def __init__(self, env, action_key="action", pref_key="expert_action", config: ExpertConfig | None = None):
        super().__init__()
        subs = _sub_envs(env)
        if subs is None:
            raise ValueError("BatchedExpert needs a batched orchard pipeline (make_env(..., num_envs=N)); "
                             "use PushAndGraspExpert for one env")
        if tuple(env.batch_size) != (len(subs),):
            raise ValueError(f"env batch size {tuple(env.batch_size)} does not match its {len(subs)} orchard envs")
        self.experts = [PushAndGraspExpert(e, action_key=action_key, pref_key=pref_key, config=config)
                        for e in subs]
        found = pipeline_shield(env)  # each sub-env is bare; the shield the experts drive through is the batch's
        for expert in self.experts:
            expert._bind_shield(found)  # a forecast each: it holds its rehearsal's state
        self.in_keys = list(self.experts[0].in_keys)
        self.action_key, self.pref_key = action_key, pref_key
        self.out_keys = [action_key, pref_key]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        n = len(self.experts)
        if tuple(td.batch_size) != (n,):
            raise ValueError(f"BatchedExpert drives {n} envs; got batch size {tuple(td.batch_size)}")
        rows = [expert(td[i].select(*self.in_keys, *(expert.forecast.map_keys if expert.forecast else ()),
                                    strict=False))
                for i, expert in enumerate(self.experts)]
        td.set(self.action_key, torch.stack([r[self.action_key] for r in rows]))
        td.set(self.pref_key, torch.stack([r[self.pref_key] for r in rows]))
        return td
