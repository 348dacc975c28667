"""Composer entities of the orchard: each owns its MJCF and its observables.

Collision bits (contype / conaffinity), chosen so that the task's explicit contact pairs (Table 2 friction)
are the only contacts between fingers, fruit and flexible branches:

    robot links   1 / 0      trunk, rigid branches, bin, floor   2 / 1
    fingers       8 / 2      flexible branch segments            4 / 1
    fruit        16 / 0      (fruit touches only through the task's pairs)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import torch
from dm_control import composer, mjcf
from dm_control.composer.observation import observable

from pushavoid_trl.kinematics import ARM_XML, JOINTS, PRIMITIVE_DIRECTIONS, STEP
from pushavoid_trl.conventions import gripper as geom_
from pushavoid_trl.conventions.camera import EYE_IN_HAND, mujoco_camera_pose

ROBOT_BITS = dict(contype=1, conaffinity=0)
FINGER_BITS = dict(contype=8, conaffinity=2)
RIGID_BITS = dict(contype=2, conaffinity=1)
FLEX_BITS = dict(contype=4, conaffinity=1)
FRUIT_BITS = dict(contype=16, conaffinity=0)
HIDDEN_Z = -20.0  # unused tree slots are parked below the floor


_PRIMITIVE_STEPS = (PRIMITIVE_DIRECTIONS * STEP).float()  # row i: the Cartesian step of arm primitive i


def _write_ctrl(physics, actuator_ids: np.ndarray, value) -> None:
    """``physics.bind(actuators).ctrl = value`` without the bind: the same write, and the same dirty mark, so that
    dm_control's lazy forward (and the task's, ``HarvestTask._update_phase``) runs as after a binding write."""
    physics.data.ctrl[actuator_ids] = value
    physics.mark_as_dirty()


def _f32(value, random_state=None):
    """Observables are float32 like the rest of the pipeline (a corruptor is composer's post-process hook)."""
    return np.asarray(value, dtype=np.float32)


class Arm(composer.Entity):
    """The RPPR arm of ``pushavoid_trl/assets/arm.xml`` (the file pytorch-kinematics loads too)."""

    def _build(self, name: str = "arm"):
        self._mjcf_root = mjcf.from_path(str(ARM_XML))
        self._mjcf_root.model = name
        self.joints = [self._mjcf_root.find("joint", j) for j in JOINTS]
        self.actuators = [self._mjcf_root.find("actuator", j) for j in JOINTS]
        self.tcp_site = self._mjcf_root.find("site", "tcp")
        self.gripper_mount = self._mjcf_root.find("site", "gripper_mount")
        self.camera_mount = self._mjcf_root.find("site", "camera_mount")
        self.link_geoms = self._mjcf_root.find_all("geom")

    # the commanded configuration is re-synchronised with the measured one when the arm lags it by more than
    # this (weighted per joint: yaw 0.8, lift and reach 1, the wrist not at all), e.g. held back by a contact
    RESYNC_WEIGHTS = np.array([0.8, 1.0, 1.0, 0.0])
    RESYNC_TOL = 0.005

    def ik_request(self, physics, primitive: int, q_cmd: np.ndarray) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
        """(q_cmd', q (4,), dx (3,)): the IK step that arm primitive ``primitive`` (0..5) asks for, integrated on
        the commanded configuration ``q_cmd`` (returned re-synchronised when the arm is held back, so that the
        commanded target never runs away from a blocked arm)."""
        q_meas = physics.data.qpos[self.qpos_adr]  # a fancy index: a copy
        if np.max(np.abs(q_meas - q_cmd) * self.RESYNC_WEIGHTS) > self.RESYNC_TOL:
            q_cmd = q_meas
        return q_cmd, torch.as_tensor(q_cmd, dtype=torch.float32), _PRIMITIVE_STEPS[int(primitive)]

    def execute_primitive(self, physics, kin, primitive: int, q_cmd: np.ndarray,
                          q_solved: torch.Tensor | None = None) -> np.ndarray:
        """Execute arm primitive ``primitive``: solve its IK step with ``kin`` (``ArmKinematics``) unless a batched
        env solved it already (``q_solved``), and command the joint position actuators. Returns the new
        commanded configuration."""
        if q_solved is None:
            _, q0, dx = self.ik_request(physics, primitive, q_cmd)
            q_solved = kin.ik_step(q0, dx)
        q_cmd = q_solved.double().numpy()
        _write_ctrl(physics, self.actuator_ids, q_cmd)
        return q_cmd

    def after_compile(self, physics, random_state) -> None:
        # rows and addresses read or written every control step (a bind costs more than the access)
        self.tcp_site_id = int(physics.bind(self.tcp_site).element_id)  # in data.site_xpos / site_xmat
        self.qpos_adr = np.array(physics.bind(self.joints).qposadr)
        self.actuator_ids = np.array(physics.bind(self.actuators).element_id)

    def _build_observables(self):
        return ArmObservables(self)

    @property
    def mjcf_model(self):
        return self._mjcf_root


class ArmObservables(composer.Observables):
    @composer.observable
    def joint_pos(self):
        return observable.MJCFFeature("qpos", self._entity.joints, corruptor=_f32)

    @composer.observable
    def joint_vel(self):
        return observable.MJCFFeature("qvel", self._entity.joints, corruptor=_f32)

    @composer.observable
    def ee_pos(self):
        return observable.MJCFFeature("xpos", self._entity.tcp_site, corruptor=_f32)

    @composer.observable
    def ee_quat(self):
        def quat(physics):
            q = np.zeros(4)
            import mujoco

            mujoco.mju_mat2Quat(q, physics.data.site_xmat[self._entity.tcp_site_id])
            return q.astype(np.float32)

        return observable.Generic(quat)


class Gripper(composer.Entity):
    """3-finger gripper, 120 mm maximal opening, silicone-like fingers, and an entrapment detector:
    a cylinder between the fingers that collides with nothing (contype 0) and is queried by distance."""

    TRAVEL = geom_.TRAVEL  # finger travel from open (r = 60 mm) to closed (r = 12 mm)
    FINGER_RADIUS = geom_.FINGER_RADIUS

    def _build(self, name: str = "gripper", r_open: float = geom_.R_OPEN):
        root = mjcf.RootElement(model=name)
        self.r_open = r_open
        root.default.geom.set_attributes(rgba=(0.2, 0.6, 0.3, 1), **ROBOT_BITS)
        palm = root.worldbody.add("body", name="palm")
        self.palm = palm
        self.palm_geom = palm.add("geom", name="palm", type="cylinder", fromto=(0, 0, 0, geom_.PALM_LENGTH, 0, 0), size=(geom_.PALM_RADIUS,),
                                  mass=0.15, rgba=(0.25, 0.25, 0.25, 1))
        self.fingers, self.finger_geoms, self.finger_joints, self.actuators = [], [], [], []
        for i, ang in enumerate(geom_.FINGER_ANGLES):
            cy, sz = math.cos(ang), math.sin(ang)
            body = palm.add("body", name=f"finger{i}", pos=(0, r_open * cy, r_open * sz))
            joint = body.add("joint", name=f"finger{i}", type="slide", axis=(0, -cy, -sz),
                             range=(0, self.TRAVEL), damping=5.0, armature=0.005)
            geom = body.add("geom", name=f"finger{i}", type="capsule", fromto=(geom_.FINGER_X[0], 0, 0, geom_.FINGER_X[1], 0, 0),
                            size=(self.FINGER_RADIUS,), mass=0.03, friction=(0.8, 0.005, 0.0001),
                            rgba=(0.85, 0.75, 0.55, 1), **FINGER_BITS)
            act = root.actuator.add("position", name=f"finger{i}", joint=joint, kp=400, kv=10,
                                    ctrlrange=(0, self.TRAVEL), forcerange=(-40, 40))
            self.fingers.append(body)
            self.finger_geoms.append(geom)
            self.finger_joints.append(joint)
            self.actuators.append(act)
        self.detector = palm.add("geom", name="entrapment_detector", type="cylinder",
                                 fromto=(0.03, 0, 0, 0.115, 0, 0), size=(r_open - self.FINGER_RADIUS - 0.003,), contype=0, conaffinity=0,
                                 group=3, rgba=(1, 0, 0, 0.15), mass=0.0)
        self._mjcf_root = root

    def _build_observables(self):
        return GripperObservables(self)

    @property
    def mjcf_model(self):
        return self._mjcf_root

    def after_compile(self, physics, random_state) -> None:
        # the fingers' qpos addresses: closure() runs twice a control step, and a bind costs more than the read
        self._finger_qposadr = np.array(physics.bind(self.finger_joints).qposadr)
        self.actuator_ids = np.array(physics.bind(self.actuators).element_id)

    def closure(self, physics) -> float:
        q = physics.data.qpos[self._finger_qposadr]
        return float(q.sum() / q.size / self.TRAVEL)  # np.mean's sum and division, without its Python layer

    def set_command(self, physics, closed: bool) -> None:
        _write_ctrl(physics, self.actuator_ids, self.TRAVEL if closed else 0.0)


class GripperObservables(composer.Observables):
    @composer.observable
    def state(self):
        return observable.Generic(lambda physics: np.array([self._entity.closure(physics)], np.float32))


CAMERA_BACKENDS = ("raycast", "egl")


MAX_CAMERA_PITCH_DEG = 60.0  # past this the fruit leaves the view at the observation pose


def check_camera_pitch(pitch_deg: float) -> float:
    """``camera_pitch_deg`` as a float, or an error naming it: a number of degrees in [0, MAX_CAMERA_PITCH_DEG]
    (what ``EyeInHandCamera`` accepts; a recipe checks it up front with this)."""
    if (isinstance(pitch_deg, bool) or not isinstance(pitch_deg, (int, float)) or not math.isfinite(pitch_deg)
            or not 0.0 <= pitch_deg <= MAX_CAMERA_PITCH_DEG):
        raise ValueError(f"camera_pitch_deg must be a number of degrees in [0, {MAX_CAMERA_PITCH_DEG:g}] (0: the "
                         f"shipped mount, looking along the approach), got {pitch_deg!r}")
    return float(pitch_deg)


CAMERA_PITCH_TOL_DEG = 1e-9  # two recorded pitches closer than this are the same camera (they round-trip as floats)


def same_camera_pitch(a: float, b: float) -> bool:
    """Whether two recorded camera pitches (a demo folder's, an actor file's, an env's) are the same camera: the one
    comparison every pitch check uses."""
    return abs(float(a) - float(b)) <= CAMERA_PITCH_TOL_DEG


class EyeInHandCamera(composer.Entity):
    """ToF RGB-D camera, FOV 81 x 56 deg (64 x 40 px keeps square pixels: 2 atan(1.6 tan 28 deg) = 80.8 deg).
    Depth is z-depth in metres with 0 where there is no return (beyond ``max_range``).

    ``backend="raycast"`` (default) casts one ray per pixel centre with ``mujoco.mj_multiRay`` from the camera
    pose and the same intrinsics: it needs no OpenGL and is ~5x cheaper than depth + segmentation through
    Mesa's llvmpipe; ``backend="egl"`` renders both with a ``mujoco.Renderer`` (the GL path, also used for RGB
    and videos). Both see the geoms of groups 0-2 (the renderer's default ``geomgroup``), so the entrapment
    detector and the spur (group 3) stay invisible either way.

    ``pitch_deg`` tilts the view down from the mount's axis (0, the shipped mount, looks along the approach and
    sees none of the finger cage; 30 deg sees 37% of it, ``benchmarks/cage_view_mount.py``). The hand-eye
    transform of ``ArmKinematics`` is the shipped mount's, which the scene generator keeps rigid branches in
    view of, so a pitched camera changes what the robot sees, not which scenes it gets."""

    FOVY = EYE_IN_HAND.fovy_deg

    def _build(self, name: str = "camera", width: int = EYE_IN_HAND.width, height: int = EYE_IN_HAND.height,
               max_range: float = EYE_IN_HAND.max_range,
               backend: str = "raycast", pitch_deg: float = 0.0):
        if backend not in CAMERA_BACKENDS:
            raise ValueError(f"camera backend must be one of {CAMERA_BACKENDS}, got {backend!r}")
        pitch_deg = check_camera_pitch(pitch_deg)
        root = mjcf.RootElement(model=name)
        # looks along the mount's +x, pitched down by pitch_deg, with its up axis in the mount's x-z plane
        # (MuJoCo cameras look along their -z, +y up): forward (cos p, 0, -sin p), up (sin p, 0, cos p)
        c, s = math.cos(math.radians(pitch_deg)), math.sin(math.radians(pitch_deg))
        self.camera = root.worldbody.add("camera", name="eye", pos=(0, 0, 0), xyaxes=(0, -1, 0, s, 0, c),
                                         fovy=self.FOVY)
        self.width, self.height, self.max_range = width, height, max_range
        self.backend, self.pitch_deg = backend, pitch_deg
        self.K = EYE_IN_HAND.intrinsics(width, height)
        # unit-z-depth rays through the pixel centres in MuJoCo's camera frame (x right, y up, looking along -z):
        # mj_multiRay returns the hit distance in units of the ray vector, so with |ray_z| = 1 it is z-depth
        u = np.arange(width) + 0.5
        v = np.arange(height) + 0.5
        uu, vv = np.meshgrid(u, v)
        rays_cv = np.stack([(uu - self.K[0, 2]) / self.K[0, 0], (vv - self.K[1, 2]) / self.K[1, 1],
                            np.ones_like(uu)], axis=-1).reshape(-1, 3)
        self._rays_mj = rays_cv * np.array([1.0, -1.0, -1.0])  # optical (OpenCV) frame -> MuJoCo camera frame
        self._ray_dist = np.empty(width * height)
        self._ray_geom = np.empty(width * height, np.int32)
        self._geomgroup = np.array([1, 1, 1, 0, 0, 0], np.uint8)
        self.cached_depth = np.zeros((height, width), np.float32)
        self.cached_segmentation = np.full((height, width), -1, np.int32)
        self._mjcf_root = root

    def after_compile(self, physics, random_state) -> None:
        # the camera's row in data.cam_xpos / cam_xmat, read every control step (a bind costs more than the read)
        self._cam_id = int(physics.bind(self.camera).element_id)

    def _build_observables(self):
        return CameraObservables(self)

    @property
    def mjcf_model(self):
        return self._mjcf_root

    def _renderer(self, physics):
        """One persistent ``mujoco.Renderer`` per compiled model and thread: dm_control's ``physics.render``
        builds a new scene on every call (~6 ms a frame here against ~0.5 ms for a kept renderer), and an EGL
        context can be current in only one thread (Ray actors call from a thread other than the builder's)."""
        import threading

        import mujoco

        model = physics.model.ptr
        key = threading.get_ident()
        renderers = self.__dict__.setdefault("_mj_renderers", {})
        entry = renderers.get(key)
        if entry is None or entry[0] is not model:
            if entry is not None:
                entry[1].close()
            entry = (model, mujoco.Renderer(model, self.height, self.width))
            renderers[key] = entry
        return entry[1]

    def render_depth(self, physics) -> np.ndarray:
        """z-depth (H, W) float32 through the GL renderer (``backend="egl"``)."""
        r = self._renderer(physics)
        r.update_scene(physics.data.ptr, camera=self._cam_id)
        r.enable_depth_rendering()
        d = r.render()
        r.disable_depth_rendering()
        d = np.where((d > 0) & (d < self.max_range), d, 0.0)
        return d.astype(np.float32)

    def render_segmentation(self, physics) -> np.ndarray:
        """Geom ids (H, W) int32 through the GL renderer, -1 where no geom is seen."""
        import mujoco

        r = self._renderer(physics)
        r.update_scene(physics.data.ptr, camera=self._cam_id)
        r.enable_segmentation_rendering()
        seg = r.render()
        r.disable_segmentation_rendering()
        ids = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        return ids.astype(np.int32)

    def raycast(self, physics) -> tuple[np.ndarray, np.ndarray]:
        """z-depth (H, W) float32 and geom ids (H, W) int32 from one ``mj_multiRay`` call per frame.

        Hits beyond the renderer's far plane (``vis.map.zfar`` x extent) count as no geom, as in the GL image;
        depth beyond ``max_range`` is 0 (no ToF return), the id stays."""
        import mujoco

        m, d = physics.model, physics.data
        R = d.cam_xmat[self._cam_id].reshape(3, 3)
        vec = self._rays_mj @ R.T  # world-frame rays, still unit z-depth
        zfar = float(m.vis.map.zfar * m.stat.extent)
        mujoco.mj_multiRay(m.ptr, d.ptr, d.cam_xpos[self._cam_id], vec.reshape(-1), self._geomgroup, 1, -1,
                           self._ray_geom, self._ray_dist, None, vec.shape[0], zfar)
        dist, geom = self._ray_dist, self._ray_geom
        hit = (geom >= 0) & (dist >= 0) & (dist < zfar)
        depth = np.where(hit & (dist < self.max_range), dist, 0.0).astype(np.float32).reshape(self.height, self.width)
        ids = np.where(hit, geom, -1).astype(np.int32).reshape(self.height, self.width)
        return depth, ids

    def cache_frame(self, physics) -> None:
        """Depth and segmentation once per control step; the observables and the task share them."""
        if self.backend == "raycast":
            self.cached_depth, self.cached_segmentation = self.raycast(physics)
        else:
            self.cached_depth = self.render_depth(physics)
            self.cached_segmentation = self.render_segmentation(physics)

    def pose(self, physics) -> np.ndarray:
        d = physics.data
        return mujoco_camera_pose(d.cam_xpos[self._cam_id], d.cam_xmat[self._cam_id]).astype(np.float32)


class CameraObservables(composer.Observables):
    @composer.observable
    def depth(self):
        return observable.Generic(lambda physics: self._entity.cached_depth)

    @composer.observable
    def segmentation(self):
        return observable.Generic(lambda physics: self._entity.cached_segmentation)

    @composer.observable
    def pose(self):
        return observable.Generic(self._entity.pose)

    @composer.observable
    def intrinsics(self):
        K = self._entity.K.astype(np.float32)
        return observable.Generic(lambda physics: K)


class Tree(composer.Entity):
    """Trunk, rigid branch slots and flexible branch slots of fixed topology (so geom ids, and with them the
    semantic lookup, stay fixed); a scenario places, sizes or parks each slot at episode start.

    A flexible branch is a chain of capsule segments, each on two hinges (bend about both axes normal to the
    segment) with k_theta = 12 N m/rad, c_theta = 0.6 N m s/rad (Table 2); contacts on branches use the
    compliance k_b = 1.2e4, c_b = 1.2e2 as solref (-stiffness, -damping)."""

    def _build(self, name: str = "tree", n_rigid: int = 5, n_flexible: int = 4, n_segments: int = 6,
               k_theta: float = 12.0, c_theta: float = 0.6, k_b: float = 1.2e4, c_b: float = 1.2e2,
               trunk_height: float = 2.5, trunk_radius: float = 0.05):
        root = mjcf.RootElement(model=name)
        solref = (-k_b, -c_b)
        bark = (0.45, 0.3, 0.18, 1)
        self.trunk = root.worldbody.add("body", name="trunk")
        self.trunk_geom = self.trunk.add("geom", name="trunk", type="capsule", fromto=(0, 0, 0, 0, 0, trunk_height),
                                         size=(trunk_radius,), rgba=bark, solref=solref, **RIGID_BITS)
        self.rigid, self.rigid_geoms = [], []
        for i in range(n_rigid):
            b = root.worldbody.add("body", name=f"rigid{i}", pos=(0, 0, HIDDEN_Z))
            g = b.add("geom", name=f"rigid{i}", type="capsule", fromto=(0, 0, 0, 0.5, 0, 0), size=(0.03,),
                      rgba=bark, solref=solref, **RIGID_BITS)
            self.rigid.append(b)
            self.rigid_geoms.append(g)
        self.flexible, self.flex_geoms, self.flex_joints = [], [], []
        seg_len = 0.1
        for i in range(n_flexible):
            parent = root.worldbody.add("body", name=f"flex{i}", pos=(0, 0, HIDDEN_Z))
            self.flexible.append(parent)
            geoms, joints = [], []
            for s in range(n_segments):
                body = parent.add("body", name=f"flex{i}_s{s}", pos=(0 if s == 0 else seg_len, 0, 0))
                for ax, axis in (("y", (0, 1, 0)), ("z", (0, 0, 1))):
                    joints.append(body.add("joint", name=f"flex{i}_s{s}_{ax}", type="hinge", axis=axis,
                                           stiffness=k_theta, damping=c_theta, armature=0.002,
                                           range=(-1.2, 1.2)))
                geoms.append(body.add("geom", name=f"flex{i}_s{s}", type="capsule",
                                      fromto=(0, 0, 0, seg_len, 0, 0), size=(0.012,), mass=0.04,
                                      rgba=(0.35, 0.6, 0.2, 1), solref=solref, **FLEX_BITS))
                parent = body
            self.flex_geoms.append(geoms)
            self.flex_joints.append(joints)
        self.spur = root.worldbody.add("body", name="spur", pos=(0, 0, HIDDEN_Z))
        self.spur.add("geom", name="spur", type="sphere", size=(0.004,), contype=0, conaffinity=0, group=3)
        self._mjcf_root = root

    @property
    def mjcf_model(self):
        return self._mjcf_root

    @property
    def all_flex_geoms(self):
        return [g for gs in self.flex_geoms for g in gs]


class Fruit(composer.Entity):
    """An apple (radius 35-45 mm, set per episode) on a free joint; its stem is the task's weld to the spur."""

    def _build(self, name: str = "fruit", radius: float = 0.04):
        root = mjcf.RootElement(model=name)
        self.body = root.worldbody.add("body", name="apple")
        self.geom = self.body.add("geom", name="apple", type="sphere", size=(radius,), mass=0.2,
                                  rgba=(0.8, 0.1, 0.1, 1), **FRUIT_BITS)
        self._mjcf_root = root

    @property
    def mjcf_model(self):
        return self._mjcf_root


BIN_HALF = (0.14, 0.14, 0.1)  # m: the bin's half extents (x, y, wall height)


class Bin(composer.Entity):
    """An open box that fruit is released into."""

    def _build(self, name: str = "bin", half: tuple[float, float, float] = BIN_HALF):
        root = mjcf.RootElement(model=name)
        hx, hy, hz = half
        t = 0.01
        body = root.worldbody.add("body", name="bin")
        c = dict(rgba=(0.3, 0.35, 0.8, 1), **RIGID_BITS)
        self.geoms = [
            body.add("geom", name="bottom", type="box", size=(hx, hy, t), pos=(0, 0, t), **c),
            body.add("geom", name="wall_px", type="box", size=(t, hy, hz), pos=(hx, 0, hz), **c),
            body.add("geom", name="wall_nx", type="box", size=(t, hy, hz), pos=(-hx, 0, hz), **c),
            body.add("geom", name="wall_py", type="box", size=(hx, t, hz), pos=(0, hy, hz), **c),
            body.add("geom", name="wall_ny", type="box", size=(hx, t, hz), pos=(0, -hy, hz), **c),
        ]
        self.half = np.array(half)
        self._mjcf_root = root

    @property
    def mjcf_model(self):
        return self._mjcf_root


@dataclass
class OrchardEntities:
    """The entities of one orchard task. :func:`make_entities` builds them and ``make_orchard_env`` hands them to
    ``HarvestTask``, as dm_control's manipulation tasks receive their arm, hand and props from a factory; the task
    attaches them to its arena and owns only their interaction (contact pairs, welds, phases, rewards)."""

    arm: Arm
    gripper: Gripper
    camera: EyeInHandCamera
    tree: Tree
    bin: Bin
    fruit: Fruit

    def check_unattached(self) -> None:
        """A task attaches its entities; ones already attached to another task's arena cannot be reused."""
        used = [f.name for f in fields(self) if getattr(self, f.name).parent is not None]
        if used:
            raise ValueError(f"entities {used} are already attached to a model: build fresh ones with make_entities()")


def make_entities(camera_width: int = EYE_IN_HAND.width, camera_height: int = EYE_IN_HAND.height,
                  camera_backend: str = "raycast", camera_pitch_deg: float = 0.0) -> OrchardEntities:
    """Fresh entities for one :class:`HarvestTask` (camera size / backend / pitch as ``EyeInHandCamera`` takes
    them)."""
    return OrchardEntities(arm=Arm(), gripper=Gripper(),
                           camera=EyeInHandCamera(width=camera_width, height=camera_height, backend=camera_backend,
                                                  pitch_deg=camera_pitch_deg),
                           tree=Tree(), bin=Bin(), fruit=Fruit())
