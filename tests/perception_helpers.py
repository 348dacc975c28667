"""Shared helpers: run the perception transforms on the plain MuJoCo scene."""
from __future__ import annotations

import torch

from pushavoid_trl.gaussians import GaussianMapConfig, RenderConfig
from pushavoid_trl.perception.segmenter import SegmenterNoise, SimSegmenter
from pushavoid_trl.transforms import GaussianMap, GaussianRender, SemanticProbabilities
from tests.mujoco_scene import Scene


class Pipeline:
    """SemanticProbabilities -> GaussianMap -> GaussianRender called on TensorDicts of a Scene."""

    def __init__(self, scene: Scene, noise: SegmenterNoise | None = None, map_cfg=GaussianMapConfig(),
                 render_cfg=RenderConfig(), seed: int = 0) -> None:
        self.scene = scene
        self.seg = SemanticProbabilities(SimSegmenter(scene.geom_classes, noise or SegmenterNoise.off(), seed=seed))
        self.map = GaussianMap(map_cfg, seed=seed)
        self.render = GaussianRender(render_cfg, full_key="render_full")

    def step(self):
        td = self.scene.tensordict()
        self.seg(td)
        self.map(td)
        self.render(td)
        return td


def ground_truth_at_work_res(td, segmenter: SimSegmenter, work_hw):
    """GT depth and classes sampled at the working pixel centres (nearest camera pixel)."""
    seg = td["camera", "segmentation"]
    ids = torch.where(seg[..., 1] == 5, seg[..., 0].long(), torch.full_like(seg[..., 0].long(), -1))
    cls = segmenter.classes(ids)
    H, W = ids.shape
    rows = ((torch.arange(work_hw[0]) + 0.5) * H / work_hw[0]).long()
    cols = ((torch.arange(work_hw[1]) + 0.5) * W / work_hw[1]).long()
    return td["camera", "depth"][rows][:, cols], cls[rows][:, cols]


def rendered_argmax(full: torch.Tensor) -> torch.Tensor:
    probs = torch.stack([1 - full[1:4].sum(0), full[1], full[2], full[3]])
    return probs.argmax(0)


def iou(pred: torch.Tensor, gt: torch.Tensor, c: int) -> float:
    inter = ((pred == c) & (gt == c)).sum()
    union = ((pred == c) | (gt == c)).sum()
    return float(inter) / max(1, int(union))


def scene_tensordict(scene):
    """A plain-MuJoCo scene frame with the env's other keys filled in, as the perception chain expects."""
    import torch

    td = scene.tensordict()
    ids = td["camera", "segmentation"]
    td["camera", "segmentation"] = torch.where(ids[..., 1] == 5, ids[..., 0], torch.full_like(ids[..., 0], -1))
    td["arm"] = {"ee_pos": torch.tensor([0.3, 0.0, 0.5]), "ee_quat": torch.tensor([1.0, 0, 0, 0]),
                 "joint_vel": torch.zeros(4)}
    td["gripper"] = {"state": torch.zeros(1)}
    td["task"] = {"phase": torch.tensor([1])}
    return td
