"""A plain MuJoCo scene (no composer) with a camera, a fruit and branches, and a tiny TorchRL env
around it that emits the interfaces.md keys. Shared by the perception tests and the benchmark."""
from __future__ import annotations

import mujoco
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from pushavoid_trl.perception.camera import intrinsics_from_fovy, mujoco_camera_pose
from pushavoid_trl.perception.classes import BACKGROUND, FLEXIBLE, FRUIT, RIGID

FRUIT_CENTER = (0.62, 0.03, 0.50)
FRUIT_RADIUS = 0.04

SCENE_XML = f"""
<mujoco>
  <visual><global offwidth="640" offheight="480"/><quality shadowsize="0"/></visual>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <camera name="cam" pos="0.2 0 0.5" xyaxes="0 -1 0 0 0 1" fovy="56"/>
    <geom name="wall" type="box" pos="1.3 0 0.5" size="0.02 2 2" rgba="0.5 0.5 0.5 1"/>
    <geom name="fruit" type="sphere" pos="{FRUIT_CENTER[0]} {FRUIT_CENTER[1]} {FRUIT_CENTER[2]}" size="{FRUIT_RADIUS}" rgba="1 0 0 1"/>
    <geom name="branch_flex_0" type="capsule" fromto="0.55 -0.25 0.38 0.55 0.12 0.46" size="0.02" rgba="0 1 0 1"/>
    <geom name="branch_flex_1" type="capsule" fromto="0.58 0.10 0.30 0.58 0.25 0.70" size="0.02" rgba="0 1 0 1"/>
    <geom name="branch_rigid_0" type="capsule" fromto="0.75 -0.22 0.10 0.75 -0.20 0.90" size="0.035" rgba="0.4 0.2 0 1"/>
  </worldbody>
</mujoco>
"""


def geom_classes_from_names(model: mujoco.MjModel) -> torch.Tensor:
    """geom id -> class by name: fruit*, branch_flex*, branch_rigid* / trunk*; anything else 0."""
    out = torch.zeros(model.ngeom, dtype=torch.int64)
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name.startswith("fruit"):
            out[g] = FRUIT
        elif name.startswith("branch_flex"):
            out[g] = FLEXIBLE
        elif name.startswith("branch_rigid") or name.startswith("trunk"):
            out[g] = RIGID
        else:
            out[g] = BACKGROUND
    return out


class Scene:
    """MuJoCo model + renderer; ``frame()`` gives depth (H, W), segmentation (H, W, 2), pose, K."""

    def __init__(self, height: int = 40, width: int = 64, xml: str = SCENE_XML) -> None:
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.height, self.width = height, width
        self.cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "cam")
        self.fovy = float(self.model.cam_fovy[self.cam])
        mujoco.mj_forward(self.model, self.data)
        self.depth_renderer = mujoco.Renderer(self.model, height=height, width=width)
        self.depth_renderer.enable_depth_rendering()
        self.seg_renderer = mujoco.Renderer(self.model, height=height, width=width)
        self.seg_renderer.enable_segmentation_rendering()
        self.geom_classes = geom_classes_from_names(self.model)

    def geom_id(self, name: str) -> int:
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)

    def move_geom(self, name: str, delta) -> None:
        self.model.geom_pos[self.geom_id(name)] += np.asarray(delta)
        mujoco.mj_forward(self.model, self.data)

    def set_camera(self, pos) -> None:
        self.model.cam_pos[self.cam] = np.asarray(pos)
        mujoco.mj_forward(self.model, self.data)

    def render(self) -> tuple[np.ndarray, np.ndarray]:
        self.depth_renderer.update_scene(self.data, camera=self.cam)
        depth = self.depth_renderer.render().copy()
        self.seg_renderer.update_scene(self.data, camera=self.cam)
        seg = self.seg_renderer.render().copy()
        return depth, seg

    def frame(self) -> dict[str, torch.Tensor]:
        depth, seg = self.render()
        pose = mujoco_camera_pose(self.data.cam_xpos[self.cam], self.data.cam_xmat[self.cam])
        K = intrinsics_from_fovy(self.fovy, self.width, self.height)
        return {
            "depth": torch.as_tensor(depth, dtype=torch.float32),
            "segmentation": torch.as_tensor(seg, dtype=torch.int32),
            "pose": torch.as_tensor(pose, dtype=torch.float32),
            "intrinsics": torch.as_tensor(K, dtype=torch.float32),
        }

    def tensordict(self) -> TensorDict:
        f = self.frame()
        return TensorDict({"camera": f}, batch_size=[])

    def close(self) -> None:
        self.depth_renderer.close()
        self.seg_renderer.close()


class SceneCameraEnv(EnvBase):
    """A tiny TorchRL env: the action moves the camera (m); observations follow interfaces.md
    (camera/*, arm/* with the ee at the camera, gripper/state, task/phase). Segmentation is emitted
    as geom ids (H, W) i32, -1 = not a geom, as the orchard env does."""

    def __init__(self, scene: Scene, max_steps: int = 50) -> None:
        super().__init__(batch_size=torch.Size([]))
        self.scene = scene
        self.max_steps = max_steps
        H, W = scene.height, scene.width
        self.observation_spec = Composite(
            camera=Composite(
                depth=Unbounded(shape=(H, W), dtype=torch.float32),
                segmentation=Unbounded(shape=(H, W), dtype=torch.int32),
                pose=Unbounded(shape=(4, 4), dtype=torch.float32),
                intrinsics=Unbounded(shape=(3, 3), dtype=torch.float32),
            ),
            arm=Composite(
                ee_pos=Unbounded(shape=(3,), dtype=torch.float32),
                ee_quat=Unbounded(shape=(4,), dtype=torch.float32),
                joint_vel=Unbounded(shape=(4,), dtype=torch.float32),
            ),
            gripper=Composite(state=Bounded(0.0, 1.0, shape=(1,), dtype=torch.float32)),
            task=Composite(phase=Categorical(4, shape=(1,), dtype=torch.int64)),
        )
        self.action_spec = Bounded(-0.01, 0.01, shape=(3,), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32)
        self._start = scene.model.cam_pos[scene.cam].copy()
        self._t = 0

    def _obs(self) -> TensorDict:
        f = self.scene.frame()
        ids = f["segmentation"][..., 0]
        ids = torch.where(f["segmentation"][..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ids, torch.full_like(ids, -1))
        f["segmentation"] = ids
        return TensorDict(
            {
                "camera": f,
                "arm": {
                    "ee_pos": f["pose"][:3, 3].clone(),
                    "ee_quat": torch.tensor([1.0, 0.0, 0.0, 0.0]),
                    "joint_vel": torch.zeros(4),
                },
                "gripper": {"state": torch.zeros(1)},
                "task": {"phase": torch.tensor([min(self._t // 10, 3)], dtype=torch.int64)},
            },
            batch_size=[],
        )

    def _reset(self, tensordict):
        self._t = 0
        self.scene.set_camera(self._start)
        return self._obs()

    def _step(self, tensordict):
        self._t += 1
        a = tensordict["action"].clamp(-0.01, 0.01).numpy()
        self.scene.set_camera(self.scene.model.cam_pos[self.scene.cam] + a)
        out = self._obs()
        out["reward"] = torch.zeros(1)
        out["done"] = torch.tensor([self._t >= self.max_steps])
        out["terminated"] = out["done"].clone()
        return out

    def _set_seed(self, seed):
        return seed
