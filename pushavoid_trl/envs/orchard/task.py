"""HarvestTask: the composer task that owns the episode logic, the phases and the six reward terms.

Phases are event-driven (paper section 3.2): Observation (fruit not yet localized) -> Approach (fruit seen,
moving to the pre-grasp pose) -> Grasping (close executed with the fruit in the graspable region) ->
Placing (three-finger closure detected; the fruit is carried) -> success when released over the bin.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, fields

import mujoco
import numpy as np
import torch
from dm_control import composer
from dm_env import specs
from dm_control.composer.observation import observable

from pushavoid_trl.conventions import classes
from pushavoid_trl.conventions.gripper import CAGE_GEOMETRY_RANGE, CAGE_GEOMETRY_SLOTS
from pushavoid_trl.envs.orchard import scenarios as sc
from pushavoid_trl.envs.orchard.entities import (
    HIDDEN_Z, RIGID_BITS, OrchardEntities, make_entities,
)
from pushavoid_trl.kinematics import CLOSE, OPEN, ArmKinematics

OBSERVATION, APPROACH, GRASPING, PLACING = range(4)
PHASES = ("observation", "approach", "grasping", "placing")
BIN_POS = np.array([0.35, -0.55, 0.0])
RELEASE_TOP = 0.8  # m over the bin's base: a fruit released under this, over the bin's footprint, is binned (_in_bin)


CLOSED_SEVERITIES = ("at_close", "while_closed")  # HarvestTask(closed_severity=...): see there
CLOSE_SETTLED = 0.01  # closure change in a control step (fraction of the 48 mm travel) below which a closing ended


def _is_number(v) -> bool:
    """A real int or float (a bool is an int to Python, but never a coefficient or a length here)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


@dataclass
class RewardConfig:
    """Coefficients of section 2.6; their order must respect k_sc > sigma_danger > (k_g, k_p, k_t, gamma_t).

    The danger term is charged per danger *onset* (a step with entrapment or rigid contact after a step
    without), ``sigma_danger`` each, plus ``danger_step`` for every step in danger, and its sum over an episode
    is capped at ``danger_cap``. Charging ``sigma_danger`` on every step (the literal reading) made a harvest
    with 15 trapped steps worth less than doing nothing; see docs/learning_signal.md for the measurements
    behind the defaults.
    """

    k_g: float = 4.0  # per metre of progress to the current phase's target
    k_p: float = 4.0  # per metre of progress to the fruit (Approach, Grasping)
    k_t: float = 4.0  # per metre of progress to the bin (Placing)
    k_sc: float = 25.0  # per completed phase
    gamma_t: float = 1e-4  # r_time = -gamma_t * t
    sigma_danger: float = 5.0  # per onset of entrapment or rigid contact
    danger_step: float = 0.25  # per step with entrapment or rigid contact (below sigma_danger)
    danger_cap: float = 20.0  # most the danger term can take from one episode (math.inf: no cap)

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            finite_ok = f.name == "danger_cap" and v == math.inf
            if not _is_number(v) or not (math.isfinite(v) or finite_ok) or v < 0:
                raise ValueError(f"reward.{f.name} must be a finite number >= 0, got {v!r}")
        if not self.k_sc > self.sigma_danger > max(self.k_g, self.k_p, self.k_t, self.gamma_t):
            raise ValueError(
                "reward coefficients break the paper's priority k_sc > sigma_danger > k_g, k_p, k_t, gamma_t: "
                f"k_sc={self.k_sc}, sigma_danger={self.sigma_danger}, k_g={self.k_g}, k_p={self.k_p}, "
                f"k_t={self.k_t}, gamma_t={self.gamma_t}"
            )
        if not self.danger_step < self.sigma_danger:
            raise ValueError(f"reward.danger_step={self.danger_step} must be below "
                             f"reward.sigma_danger={self.sigma_danger} (an onset costs more than a step)")
        if self.danger_cap < self.sigma_danger:
            raise ValueError(f"reward.danger_cap={self.danger_cap} must be >= reward.sigma_danger="
                             f"{self.sigma_danger} (the cap must allow at least one onset)")

    def danger(self, in_danger: bool, was_in_danger: bool, charged: float) -> float:
        """Danger charge (>= 0) of one step, given the charge already taken this episode."""
        if not in_danger:
            return 0.0
        c = self.danger_step + (0.0 if was_in_danger else self.sigma_danger)
        return max(0.0, min(c, self.danger_cap - charged))


def _norm(v: np.ndarray) -> float:
    """``np.linalg.norm`` of a 1-d vector, computed as it computes it (``sqrt(v . v)``), without its Python layer:
    the task takes a few norms every control step."""
    return math.sqrt(v.dot(v))


def _quat_x_to(direction: np.ndarray) -> np.ndarray:
    """Quaternion (wxyz) that turns the +x axis onto ``direction``."""
    d = direction / np.linalg.norm(direction)
    x = np.array([1.0, 0.0, 0.0])
    axis = np.cross(x, d)
    s, c = np.linalg.norm(axis), float(x @ d)
    if s < 1e-9:
        return np.array([1.0, 0, 0, 0]) if c > 0 else np.array([0.0, 0, 0, 1])
    angle = math.atan2(s, c)
    axis = axis / s
    return np.concatenate([[math.cos(angle / 2)], axis * math.sin(angle / 2)])


def _look_at_xyaxes(eye, target) -> tuple:
    """MuJoCo camera xyaxes that look from ``eye`` at ``target`` with +z up (cameras look along -z)."""
    f = np.asarray(target, float) - np.asarray(eye, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return tuple(np.concatenate([x, y]).round(6))


class HarvestTask(composer.Task):
    """One fruit, one tree, one arm: reach the fruit behind its branches, grasp it, detach it, bin it."""

    def __init__(self, scenario: str = "random", reward: RewardConfig | None = None, camera_width: int | None = None,
                 camera_height: int | None = None, control_timestep: float = 0.05, physics_timestep: float = 0.002,
                 grasp_radius: float | None = None, stem_break_force: float = 15.0, stem_break_distance: float = 0.015,
                 pregrasp_standoff: float = 0.12, render_camera: bool = True,
                 camera_backend: str | None = None, severe_entrapment_s: float = 1.0,
                 closed_severity: str = "at_close", entities: OrchardEntities | None = None,
                 cage_geometry: bool = False):
        """``entities`` are the task's arm, gripper, camera, tree, bin and fruit (``make_orchard_env`` builds them
        with :func:`make_entities`); without them the task builds its own from ``camera_*`` (defaults
        ``EYE_IN_HAND``, ray-cast backend). Camera options go to the factory, so they are refused with entities.
        ``cage_geometry=True`` adds the observable ``info/cage_geometry`` (:meth:`cage_geometry`, a privileged
        sensor for ``make_env(cage_sensor="geometry")``); off, nothing computes it."""
        sc.check_scenario(scenario)
        if not _is_number(severe_entrapment_s) or not math.isfinite(severe_entrapment_s) or severe_entrapment_s <= 0:
            raise ValueError(f"severe_entrapment_s must be a finite number of seconds > 0, got {severe_entrapment_s!r}")
        if not isinstance(cage_geometry, bool):
            raise ValueError(f"cage_geometry must be a bool, got {cage_geometry!r}")
        if not isinstance(control_timestep, (int, float)) or not control_timestep > 0:
            raise ValueError(f"control_timestep must be > 0, got {control_timestep!r}")
        # severe entrapment (the metric's "entanglement that impedes operation", the paper's "a flexible branch got
        # stuck in the gripper"): a branch trapped this many control steps in a row (severe_entrapment_s of sim
        # time), or one the fingers close on. closed_severity says which closed-finger entrapment counts:
        # "at_close" a branch in the cage while the fingers are closing (closed into the fingers, or blocking
        # closure), for as long as it then stays in; "while_closed" (sessions 7-12) any step in the cage after a
        # close command, so a branch brushing through the finger gaps for a few steps while the fruit is carried
        # counted too (docs/learning_signal.md, "Session 13")
        self.severe_entrapment_steps = max(1, math.ceil(severe_entrapment_s / control_timestep - 1e-9))
        if closed_severity not in CLOSED_SEVERITIES:
            raise ValueError(f"closed_severity must be one of {CLOSED_SEVERITIES}, got {closed_severity!r}")
        self.closed_severity = closed_severity
        self.scenario = scenario
        self.reward_cfg = reward or RewardConfig()
        # the graspable region (paper section 3.2: "the end-effector is in the graspable region"; its size is not
        # given): by default the TCP inside the fruit (distance < its radius, 35-45 mm), so that every grasp point
        # the expert plans (up to 3 cm off the centre for rigid clearance) lies inside it with margin; the 3 cm
        # sphere used before put those grasps on its edge (docs/world.md). A number fixes it in metres.
        if grasp_radius is not None and (not _is_number(grasp_radius) or not math.isfinite(grasp_radius)
                                         or grasp_radius <= 0):
            raise ValueError(f"grasp_radius must be None (the fruit's radius) or a finite number of metres > 0, "
                             f"got {grasp_radius!r}")
        self.grasp_radius = grasp_radius
        self.stem_break_force = stem_break_force
        self.stem_break_distance = stem_break_distance
        self.pregrasp_standoff = pregrasp_standoff
        # render_camera=False skips the camera (frames stay blank, the fruit counts as localized): only for
        # measuring the env's own overhead against raw physics
        self.render_camera = render_camera
        self.kin = ArmKinematics()

        camera = dict(camera_width=camera_width, camera_height=camera_height, camera_backend=camera_backend)
        camera = {k: v for k, v in camera.items() if v is not None}
        if entities is None:
            entities = make_entities(**camera)
        elif camera:
            raise ValueError(f"{sorted(camera)} configure the camera entity: pass them to make_entities(), "
                             "not with ready-built entities")
        entities.check_unattached()
        self._arena = composer.Arena()
        root = self._arena.mjcf_model
        root.option.integrator = "implicitfast"
        root.option.cone = "elliptic"
        root.visual.quality.shadowsize = 0  # shadows cost 20x in RGB renders and carry no information here
        # MuJoCo's clip planes scale with the model extent, which the parked tree slots (z = -20) inflate to
        # ~40 m: the default znear (1% of it) would clip everything within 0.4 m of the camera
        root.statistic.extent = 3.0
        root.statistic.center = (0.6, 0.0, 1.0)
        root.visual.map.znear = 0.01  # x extent = 3 cm
        root.visual.map.zfar = 2.0  # x extent = 6 m
        root.worldbody.add("light", pos=(0.3, 0, 3.0), dir=(0.2, 0, -1), directional=True)
        self.overview = root.worldbody.add("camera", name="overview", pos=(-0.25, 1.45, 1.95),
                                           xyaxes=_look_at_xyaxes((-0.25, 1.45, 1.95), (0.7, 0.0, 1.05)))
        root.worldbody.add("geom", name="floor", type="plane", size=(3, 3, 0.1), rgba=(0.35, 0.3, 0.25, 1),
                           **RIGID_BITS)

        self.arm, self.gripper, self.camera = entities.arm, entities.gripper, entities.camera
        self.tree, self.bin, self.fruit = entities.tree, entities.bin, entities.fruit
        self.arm.attach(self.gripper, attach_site=self.arm.gripper_mount)
        self.arm.attach(self.camera, attach_site=self.arm.camera_mount)
        self._arena.attach(self.arm)
        self._arena.attach(self.tree)
        self._arena.attach(self.bin).pos = BIN_POS
        self._arena.add_free_entity(self.fruit)

        # Interaction parameters between entities belong to the task (Table 2 friction pairs).
        fingers = self.gripper.finger_geoms + [self.gripper.palm_geom]
        flex = self.tree.all_flex_geoms
        for g in fingers:
            root.contact.add("pair", geom1=self.fruit.geom, geom2=g, condim=4, friction=(0.80, 0.80, 0.005, 1e-4, 1e-4))
            for b in flex:
                root.contact.add("pair", geom1=g, geom2=b, condim=3, friction=(0.60, 0.60, 0.005, 1e-4, 1e-4))
        for b in flex:
            root.contact.add("pair", geom1=self.fruit.geom, geom2=b, condim=3, friction=(0.35, 0.35, 0.005, 1e-4, 1e-4))
        for b in self.bin.geoms:
            root.contact.add("pair", geom1=self.fruit.geom, geom2=b, condim=3, friction=(0.5, 0.5, 0.005, 1e-4, 1e-4))
        # the stem (breaks on pull) and the grasp (holds a detected three-finger grasp firmly, so that carrying
        # the fruit does not hinge on friction tuning; the fingers still close and collide physically)
        self._stem = root.equality.add("weld", name="stem", body1=self.tree.spur, body2=self.fruit.body,
                                       solref=(0.02, 1.0))
        self._grasp = root.equality.add("weld", name="grasp", body1=self.gripper.palm, body2=self.fruit.body,
                                        active=False, solref=(0.01, 1.0))

        for obs in (self.arm.observables, self.gripper.observables, self.camera.observables):
            for o in obs.as_dict().values():
                o.enabled = True
        self._task_observables = {
            "task/phase": observable.Generic(lambda p: np.array([self._phase], dtype=np.int64)),
            "info/rigid_contact": observable.Generic(lambda p: np.array([self._rigid_contact])),
            "info/entrapment": observable.Generic(lambda p: np.array([self._entrapment])),
            "info/severe_entrapment": observable.Generic(lambda p: np.array([self._severe])),
            # the paper's harmful collision (rigid contact or severe entrapment) in this step, and whether one
            # happened at any step of the episode so far (read at the last step, it is the episode's flag)
            "info/harmful_collision": observable.Generic(lambda p: np.array([self._rigid_contact or self._severe])),
            "info/episode_collision": observable.Generic(lambda p: np.array([self._episode_collision])),
            "info/grasped": observable.Generic(lambda p: np.array([self._ever_grasped])),
            "info/harvested": observable.Generic(lambda p: np.array([self._harvested])),
            "info/diverged": observable.Generic(lambda p: np.array([self._diverged])),
            "info/localized": observable.Generic(lambda p: np.array([self._localized])),
            "info/sim_time": observable.Generic(lambda p: np.array([self._sim_time], dtype=np.float32)),
            "info/fruit_pos": observable.Generic(
                lambda p: np.asarray(p.data.xpos[self._fruit_body_id], dtype=np.float32).copy()),
        }
        if cage_geometry:
            self._task_observables["info/cage_geometry"] = observable.Generic(self.cage_geometry)
        for o in self._task_observables.values():
            o.enabled = True
        self.set_timesteps(control_timestep=control_timestep, physics_timestep=physics_timestep)
        self._replay: sc.Scene | None = None  # the next episode's scene, when given (replay_scene)
        self._reset_state()

    # ------------------------------------------------------------------------------- composer API
    @property
    def root_entity(self):
        return self._arena

    def action_spec(self, physics):
        """One primitive index: 0 +x, 1 -x, 2 +y, 3 -y, 4 +z, 5 -z, 6 open, 7 close."""
        return specs.DiscreteArray(8, dtype=np.int64, name="primitive")

    @property
    def task_observables(self):
        return self._task_observables

    def _reset_state(self):
        self._phase = OBSERVATION
        self._rigid_contact = self._step_rigid = self._entrapment = self._grasped = self._ever_grasped = False
        self._severe = self._closed_cmd = self._was_danger = self._episode_collision = False
        self._entrap_run = 0
        self._closing = self._caught = False  # the fingers are closing / the current entrapment began in a closing
        self._closure = 0.0
        self._danger_charged = 0.0
        self._harvested = self._diverged = self._dropped = self._localized = self._stem_broken = False
        self._sim_time = 0.0
        self._steps = 0
        self._reward = 0.0
        self._reward_terms: dict[str, float] = {}
        self.scene: sc.Scene | None = None
        self._q_next: torch.Tensor | None = None
        self.executed_actions: list[int] = []  # this episode's primitives as executed (after any shield), in order:
                                               # with its scene they determine its physics (replay_history)

    def after_compile(self, physics, random_state):
        m = physics.model
        ids = lambda elems: np.array([physics.bind(e).element_id for e in elems], dtype=np.int64)
        ngeom = m.ngeom
        self._robot_mask = np.zeros(ngeom, bool)
        self._robot_mask[ids(self.arm.link_geoms + self.gripper.finger_geoms + [self.gripper.palm_geom])] = True
        self._rigid_mask = np.zeros(ngeom, bool)
        self._rigid_mask[ids([self.tree.trunk_geom] + self.tree.rigid_geoms)] = True
        # harmful[g1][g2]: a robot-rigid pair, either way round, as nested lists for after_substep's scan
        robot, rigid = self._robot_mask, self._rigid_mask
        harmful = (robot[:, None] & rigid[None, :]) | (rigid[:, None] & robot[None, :])
        self._harmful_pair = harmful.tolist()
        self._flex_ids = ids(self.tree.all_flex_geoms)
        self._tree_ids = np.concatenate([ids([self.tree.trunk_geom] + self.tree.rigid_geoms), self._flex_ids])
        self._finger_ids = ids(self.gripper.finger_geoms)
        self._fruit_id = int(physics.bind(self.fruit.geom).element_id)
        self._detector_id = int(physics.bind(self.gripper.detector).element_id)
        self._stem_id = int(physics.bind(self._stem).element_id)
        self._grasp_id = int(physics.bind(self._grasp).element_id)
        self._fruit_body_id = int(physics.bind(self.fruit.body).element_id)  # its row in data.xpos, read every step
        gc = np.zeros(ngeom, np.int64)
        gc[ids([self.tree.trunk_geom] + self.tree.rigid_geoms)] = classes.RIGID
        gc[self._flex_ids] = classes.FLEXIBLE
        gc[self._fruit_id] = classes.FRUIT
        self.geom_classes = gc

    def replay_scene(self, scene: sc.Scene) -> None:
        """The next episode uses ``scene`` instead of drawing one (once): a privileged planner's camera-less copy of
        an env rehearses its plans on the very scene of the episode it plans for (``PushAndGraspExpert``)."""
        if not isinstance(scene, sc.Scene):
            raise TypeError(f"replay_scene needs a Scene, got {type(scene).__name__}")
        self._replay = scene

    def initialize_episode(self, physics, random_state):
        self._reset_state()
        replay, self._replay = self._replay, None
        self.scene = scene = replay if replay is not None else sc.sample_scene(self.scenario, random_state)
        self._apply_scene(physics, scene)
        q0 = self.kin.observation_configuration(scene.fruit, standoff=sc.OBSERVATION_STANDOFF)
        physics.bind(self.arm.joints).qpos = q0
        physics.bind(self.arm.joints).qvel = 0.0
        physics.bind(self.arm.actuators).ctrl = q0
        physics.bind(self.gripper.finger_joints).qpos = 0.0
        self.gripper.set_command(physics, closed=False)
        self._q_cmd = q0.copy()
        physics.data.eq_active[self._stem_id] = 1
        physics.data.eq_active[self._grasp_id] = 0
        physics.forward()
        self._balance_branches(physics)
        self._fruit_rest = physics.bind(self.fruit.body).xpos.copy()
        self._set_weld(physics, self._stem_id, self.tree.spur, self.fruit.body)
        self._warnings = int(physics.data.warning.number.sum())
        self._render(physics)
        self._prev_dist = self._distances(physics)
        self._save_good_state(physics)

    def _apply_scene(self, physics, scene: sc.Scene) -> None:
        t = self.tree
        physics.bind(t.trunk).pos = scene.trunk
        for i, (body, geom) in enumerate(zip(t.rigid, t.rigid_geoms)):
            if i < len(scene.rigid):
                rb = scene.rigid[i]
                length = float(np.linalg.norm(rb.end - rb.start))
                physics.bind(body).pos = rb.start
                physics.bind(body).quat = _quat_x_to(rb.end - rb.start)
                self._resize_capsule(physics, geom, rb.radius, length)
            elif i < len(scene.rigid) + len(scene.neighbours):
                # neighbour trunks of the row (spacing 1.0 m) reuse the rigid slots, standing upright
                physics.bind(body).pos = scene.neighbours[i - len(scene.rigid)]
                physics.bind(body).quat = _quat_x_to(np.array([0.0, 0.0, 1.0]))
                self._resize_capsule(physics, geom, sc.TRUNK_RADIUS, sc.TREE_HEIGHT)
            else:
                physics.bind(body).pos = (3.0 + i, 0.0, HIDDEN_Z)
        for i, (parent, geoms) in enumerate(zip(t.flexible, t.flex_geoms)):
            joints = physics.bind(t.flex_joints[i])
            joints.qpos = 0.0
            joints.qvel = 0.0
            if i < len(scene.flexible):
                fb = scene.flexible[i]
                physics.bind(parent).pos = fb.root
                physics.bind(parent).quat = _quat_x_to(fb.direction)
                for s, g in enumerate(geoms):
                    if s > 0:
                        physics.bind(g.parent).pos = (fb.seg_len, 0.0, 0.0)
                    self._resize_capsule(physics, g, fb.radius, fb.seg_len)
            else:
                physics.bind(parent).pos = (-3.0 - i, 0.0, HIDDEN_Z)
        physics.bind(t.spur).pos = scene.fruit + np.array([0.0, 0.0, scene.fruit_radius + 0.03])
        fg = physics.bind(self.fruit.geom)
        fg.size = (scene.fruit_radius, 0, 0)
        fg.rbound = scene.fruit_radius
        fg.aabb = (0, 0, 0, scene.fruit_radius, scene.fruit_radius, scene.fruit_radius)
        self.fruit.set_pose(physics, position=scene.fruit, quaternion=(1.0, 0.0, 0.0, 0.0))
        self.fruit.set_velocity(physics, velocity=(0, 0, 0), angular_velocity=(0, 0, 0))

    def _balance_branches(self, physics) -> None:
        """Set each branch hinge's spring reference so that the sampled straight branch is the equilibrium under
        gravity: k (q - q_ref) + bias(q) = 0 at q = 0 gives q_ref = bias / k. The scene is then at rest at t = 0,
        exactly as sampled, and a pushed branch springs back to it."""
        joints = physics.bind([j for js in self.tree.flex_joints for j in js])
        bias = physics.data.qfrc_bias[joints.dofadr]
        physics.model.qpos_spring[joints.qposadr] = bias / joints.stiffness

    @staticmethod
    def _resize_capsule(physics, geom, radius: float, length: float) -> None:
        """Capsule from the body origin along +x: MuJoCo stores it as a z-capsule centred at length/2."""
        g = physics.bind(geom)
        g.size = (radius, length / 2, 0)
        g.pos = (length / 2, 0, 0)
        g.rbound = length / 2 + radius
        g.aabb = (0, 0, 0, radius, radius, length / 2 + radius)

    @staticmethod
    def _set_weld(physics, eq_id: int, body1, body2) -> None:
        """Weld body2 to body1 at their current relative pose (eq_data: anchor, relpos, relquat, torquescale)."""
        b1, b2 = physics.bind(body1), physics.bind(body2)
        R1 = b1.xmat.reshape(3, 3)
        R2 = b2.xmat.reshape(3, 3)
        relquat = np.zeros(4)
        mujoco.mju_mat2Quat(relquat, (R1.T @ R2).flatten())
        data = physics.model.eq_data[eq_id]
        data[0:3] = 0.0
        data[3:6] = R1.T @ (b2.xpos - b1.xpos)
        data[6:10] = relquat
        data[10] = 1.0

    # -------------------------------------------------------------------------------------- steps
    def before_step(self, physics, action, random_state):
        a = np.asarray(action)
        if a.shape not in ((), (1,)) or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"action must be one primitive index (int, shape () or (1,)), got shape "
                             f"{a.shape} dtype {a.dtype}: {a!r}")
        a = int(a.reshape(()))
        if not 0 <= a < 8:
            raise ValueError(f"primitive index must be in 0..7, got {a}")
        self._action = a
        self.executed_actions.append(a)
        # MuJoCo resets the state on a bad qacc/qpos and dm_control would raise mid-step, which leaves composer's
        # observation schedule stale; the task handles divergence itself in after_step instead.
        self._suppress = contextlib.ExitStack()
        self._suppress.enter_context(physics.suppress_physics_errors())
        self._step_rigid = False
        if a < OPEN:
            q_solved, self._q_next = self._q_next, None
            self._q_cmd = self.arm.execute_primitive(physics, self.kin, a, self._q_cmd, q_solved)
        else:
            self.gripper.set_command(physics, closed=(a == CLOSE))
            if a == CLOSE and not self._closed_cmd:
                self._closing = True  # a new close: it lasts until the fingers stop moving (_update_contacts)
            elif a == OPEN:
                self._closing = False
            self._closed_cmd = a == CLOSE

    def ik_request(self, physics, action: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(q (4,), dx (3,)) float32: the IK step that arm primitive ``action`` (0..5) asks for this step.

        Integrates on the commanded configuration, re-synchronising it with the measured one when the arm is
        held back (contact), so that the commanded target never runs away from a blocked arm. A batched env
        solves the requests of all its envs in one ``ik_step`` call and hands each result to
        :meth:`set_ik_solution` before stepping."""
        self._q_cmd, q0, dx = self.arm.ik_request(physics, action, self._q_cmd)
        return q0, dx

    def set_ik_solution(self, q: torch.Tensor) -> None:
        """The joint target of the next arm primitive, solved outside (one batched IK call for many envs)."""
        self._q_next = q

    def after_substep(self, physics, random_state):
        """Flag a robot-rigid contact at this substep. Runs 25 times a control step, so it reads MuJoCo's own
        ``MjData`` and scans the few contacts in Python (a lookup table, not numpy masks: ~0.9 us against ~6.6 us
        a call), and stops once the step is flagged."""
        if self._step_rigid:
            return
        d = physics.data.ptr
        if d.ncon:
            harmful = self._harmful_pair
            for g1, g2 in d.contact.geom.tolist():
                if harmful[g1][g2]:
                    self._step_rigid = True
                    return

    def after_step(self, physics, random_state):
        self._suppress.close()
        self._steps += 1
        self._sim_time = self._steps * self.control_timestep
        d = physics.data
        warnings = int(d.warning.number.sum())
        finite = np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
        if warnings > self._warnings or not finite:
            # physics diverged: keep the last good state so that observations stay finite, and flag it
            self._warnings = warnings
            physics.set_state(self._good_state)
            d.ctrl[:] = self._good_ctrl
            physics.forward()
            self._diverged = True
            self._reward = 0.0
            return
        self._update_contacts(physics)
        completed = self._update_phase(physics)
        terms = self._reward_terms_for(physics, completed)
        self._reward_terms = terms
        self._reward = float(sum(terms.values()))
        self._save_good_state(physics)

    def _update_contacts(self, physics) -> None:
        """This step's rigid contact (seen at any substep), entrapment, severe entrapment and the episode flag."""
        self._rigid_contact = self._step_rigid
        closure = self.gripper.closure(physics)
        self._entrapment = self._check_entrapment(physics, closure)
        self._entrap_run = self._entrap_run + 1 if self._entrapment else 0
        # a branch in the cage while the fingers close is caught, and stays caught while it stays in the cage
        self._caught = self._entrapment and (self._caught or self._closing)
        if self._closing and abs(closure - self._closure) < CLOSE_SETTLED:
            self._closing = False  # the fingers stopped: on the fruit, on a branch, or fully closed
        self._closure = closure
        closed = self._caught if self.closed_severity == "at_close" else self._closed_cmd
        self._severe = self._entrapment and (closed or self._entrap_run >= self.severe_entrapment_steps)
        self._episode_collision |= self._rigid_contact or self._severe

    def _update_phase(self, physics) -> int:
        """Render, then advance the phase machine (localize, reach, grasp, detach, release); returns how many
        phases this step completed (the success reward counts them)."""
        d = physics.data
        completed = 0
        a = self._action
        # before_step's ctrl writes mark the physics dirty (as a binding write does, entities._write_ctrl), and
        # dm_control runs mj_forward at the next read of a derived quantity through a binding. The task's reads
        # are direct (data rows by id), so the forward runs here, where the first binding read (the TCP position,
        # or the camera pose) used to trigger it: _stem_force reads efc_force, which only a forward brings up to
        # date for this state
        if physics.is_dirty:
            physics.forward()
        self._render(physics)
        if self._phase == OBSERVATION and self._localized:
            self._phase = APPROACH
            completed += 1
        tcp = physics.data.site_xpos[self.arm.tcp_site_id]
        fruit = physics.data.xpos[self._fruit_body_id]
        gate = self.scene.fruit_radius if self.grasp_radius is None else self.grasp_radius
        if a == CLOSE and not self._grasped and self._phase == APPROACH:
            if _norm(tcp - fruit) < gate:
                self._phase = GRASPING
                completed += 1
        if (not self._grasped and self._phase == GRASPING and a == CLOSE and self._fingers_on_fruit(physics) >= 2
                and _norm(tcp - fruit) < gate + 0.01):
            self._grasped = self._ever_grasped = True
            self._set_weld(physics, self._grasp_id, self.gripper.palm, self.fruit.body)
            d.eq_active[self._grasp_id] = 1
            self._phase = PLACING
            completed += 1
        if self._grasped and not self._stem_broken:
            pull = _norm(fruit - self._fruit_rest)
            if self._stem_force(physics) > self.stem_break_force or pull > self.stem_break_distance:
                d.eq_active[self._stem_id] = 0
                self._stem_broken = True
        if a == OPEN and self._grasped:  # re-opening without a fruit (a retry) changes nothing
            d.eq_active[self._grasp_id] = 0
            self._grasped = False
            if self._stem_broken and self._in_bin(fruit):
                self._harvested = True
                completed += 1
            elif self._stem_broken:
                self._dropped = True
            else:
                self._phase = GRASPING  # released while still on the stem: the fruit still hangs there
        return completed

    def _reward_terms_for(self, physics, completed: int) -> dict[str, float]:
        """The reward terms of this step (docs/learning_signal.md); updates the distances and danger bookkeeping."""
        dist = self._distances(physics)
        prev = self._prev_dist
        r = self.reward_cfg
        danger = bool(self._entrapment or self._rigid_contact)
        terms = {
            "r_g": r.k_g * (prev["goal"] - dist["goal"]) if prev["phase"] == self._phase else 0.0,
            "r_p": r.k_p * (prev["fruit"] - dist["fruit"]) if self._phase in (APPROACH, GRASPING) else 0.0,
            "r_place": r.k_t * (prev["bin"] - dist["bin"]) if self._phase == PLACING and prev["phase"] == PLACING else 0.0,
            "r_sc": r.k_sc * completed,
            "r_time": -r.gamma_t * self._steps,
            "r_danger": -r.danger(danger, self._was_danger, self._danger_charged),
        }
        self._danger_charged -= terms["r_danger"]
        self._was_danger = danger
        self._prev_dist = dist
        return terms

    def _save_good_state(self, physics) -> None:
        """The last verified-finite state, restored if the physics diverges."""
        self._good_state = physics.get_state().copy()
        self._good_ctrl = physics.data.ctrl.copy()

    def _render(self, physics) -> None:
        if not self.render_camera:
            self._localized = True
            return
        self.camera.cache_frame(physics)
        seg = self.camera.cached_segmentation
        if not self._localized and (seg == self._fruit_id).any():
            self._localized = True

    def _distances(self, physics) -> dict:
        tcp = physics.data.site_xpos[self.arm.tcp_site_id]
        fruit = physics.data.xpos[self._fruit_body_id]
        goal = self.phase_target(physics)
        return {"phase": self._phase, "goal": _norm(tcp - goal), "fruit": _norm(tcp - fruit),
                "bin": _norm(tcp - self.bin_drop_point)}

    @property
    def bin_drop_point(self) -> np.ndarray:
        return BIN_POS + np.array([0.0, 0.0, 0.6])

    def pregrasp_point(self, physics) -> np.ndarray:
        fruit = physics.data.xpos[self._fruit_body_id].copy()
        horiz = np.append(fruit[:2] / _norm(fruit[:2]), 0.0)
        return fruit - horiz * self.pregrasp_standoff

    def phase_target(self, physics) -> np.ndarray:
        if self._phase in (OBSERVATION, APPROACH):
            return self.pregrasp_point(physics)
        if self._phase == GRASPING:
            return physics.data.xpos[self._fruit_body_id].copy()
        return self.bin_drop_point

    def _in_bin(self, p: np.ndarray) -> bool:
        rel = p - BIN_POS
        return bool(abs(rel[0]) < self.bin.half[0] and abs(rel[1]) < self.bin.half[1] and 0.0 < rel[2] < RELEASE_TOP)

    def _geoms_on_fruit(self, physics) -> np.ndarray:
        """Ids of the geoms in contact with the fruit now."""
        d = physics.data
        if not d.ncon:
            return np.zeros(0, dtype=int)
        g = d.contact.geom[: d.ncon]
        fr = (g[:, 0] == self._fruit_id) | (g[:, 1] == self._fruit_id)
        return np.where(g[:, 0] == self._fruit_id, g[:, 1], g[:, 0])[fr]

    def _fingers_on_fruit(self, physics) -> int:
        return int(np.isin(self._finger_ids, self._geoms_on_fruit(physics)).sum())

    def robot_fruit_contact(self, physics) -> bool:
        """Any robot geom (arm link, finger, palm) touching the fruit now: a diagnostic of how a policy approaches
        (``benchmarks/expert_success.py`` counts it before the final approach); no metric reads it."""
        return bool(self._robot_mask[self._geoms_on_fruit(physics)].any())

    def _stem_force(self, physics) -> float:
        d = physics.data
        rows = (d.efc_type == int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)) & (d.efc_id == self._stem_id)
        return float(np.linalg.norm(d.efc_force[rows][:3])) if rows.any() else 0.0

    def _size_detector(self, physics, closure: float) -> None:
        """The detector cylinder follows the fingers: its radius is the cage's inner radius at ``closure``, so
        closed fingers enclose nothing."""
        m = physics.model
        r_cage = self.gripper.r_open - self.gripper.TRAVEL * closure
        r_det = max(r_cage - self.gripper.FINGER_RADIUS - 0.003, 1e-4)
        half = m.geom_size[self._detector_id, 1]
        m.geom_size[self._detector_id, 0] = r_det
        m.geom_rbound[self._detector_id] = math.hypot(r_det, half)
        m.geom_aabb[self._detector_id, 3:] = (r_det, r_det, half)

    def _tree_geoms_near_detector(self, physics, margin: float) -> np.ndarray:
        """Ids of the tree's geoms whose bounding spheres come within ``margin`` of the detector's centre."""
        m, d = physics.model, physics.data
        det = d.geom_xpos[self._detector_id]
        v = d.geom_xpos[self._tree_ids] - det
        # np.linalg.norm(v, axis=1) as it computes it (sqrt of the row sums of squares), without its Python layer
        return self._tree_ids[np.sqrt((v * v).sum(1)) < m.geom_rbound[self._tree_ids] + margin]

    def _check_entrapment(self, physics, closure: float) -> bool:
        """A branch (flexible or rigid) inside the finger cage (the detector cylinder, ``_size_detector``)."""
        m, d = physics.model, physics.data
        self._size_detector(physics, closure)
        for gid in self._tree_geoms_near_detector(physics, 0.1):
            if mujoco.mj_geomDistance(m.ptr, d.ptr, self._detector_id, int(gid), 0.05, None) < 0.0:
                return True
        return False

    def cage_geometry(self, physics) -> np.ndarray:
        """``(5 * CAGE_GEOMETRY_SLOTS,)`` float32, privileged: the nearest point of each of the nearest tree geoms
        within ``CAGE_GEOMETRY_RANGE`` of the detector cylinder (sized for the fingers' current closure, as the
        entrapment detector sizes it), nearest first, each (offset from the cylinder's centre in its frame / range
        (3), signed distance / range (1; < 0 inside the cage), rigid (1)); empty slots (0, 0, 0, 1, 0). What an
        in-hand range sensor could report at best (``transforms/cage_sensor.py``)."""
        m, d = physics.model, physics.data
        self._size_detector(physics, self.gripper.closure(physics))
        centre = d.geom_xpos[self._detector_id]
        frame = d.geom_xmat[self._detector_id].reshape(3, 3)
        fromto = np.zeros(6)
        hits = []
        for gid in self._tree_geoms_near_detector(physics, CAGE_GEOMETRY_RANGE):
            dist = mujoco.mj_geomDistance(m.ptr, d.ptr, self._detector_id, int(gid), CAGE_GEOMETRY_RANGE, fromto)
            if dist < CAGE_GEOMETRY_RANGE:
                hits.append((dist, int(gid), frame.T @ (fromto[3:] - centre)))
        out = np.zeros((CAGE_GEOMETRY_SLOTS, 5), np.float32)
        out[:, 3] = 1.0
        for slot, (dist, gid, offset) in enumerate(sorted(hits, key=lambda h: (h[0], h[1]))[:CAGE_GEOMETRY_SLOTS]):
            out[slot] = (*(offset / CAGE_GEOMETRY_RANGE), dist / CAGE_GEOMETRY_RANGE, float(self._rigid_mask[gid]))
        return out.reshape(-1)

    # ----------------------------------------------------------------------------------- rewards
    def get_reward(self, physics):
        return self._reward

    def get_discount(self, physics):
        return 0.0 if (self._harvested or self._dropped) else 1.0

    def should_terminate_episode(self, physics):
        return self._harvested or self._dropped or self._diverged

    # ------------------------------------------------------------------------------- inspection
    def render_overview(self, physics, width: int = 320, height: int = 240) -> np.ndarray:
        """RGB frame of the scene from a fixed camera beside the row (for videos, not for the policy)."""
        return physics.render(height, width, camera_id="overview")

    @property
    def phase(self) -> int:
        return self._phase

    def contact_masks(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the (ngeom,) bool masks of the robot's geoms (arm links, fingers, palm) and of the rigid
        ones (trunk, rigid branches): a rigid contact is a robot-rigid pair. Valid after the model compiled."""
        return self._robot_mask.copy(), self._rigid_mask.copy()

    @property
    def reward_terms(self) -> dict:
        return dict(self._reward_terms)

    @property
    def entrapment(self) -> bool:
        return self._entrapment

    @property
    def severe_entrapment(self) -> bool:
        return self._severe

    @property
    def grasped(self) -> bool:
        return self._grasped

    @property
    def dropped(self) -> bool:
        return self._dropped
