"""TorchRL transforms that turn the eye-in-hand RGB-D camera into the paper's 425-d state.

Chain (see :func:`make_perception_transforms`)::

    SemanticProbabilities  camera/depth + camera/segmentation -> camera/sem_probs (H, W, 4)
    GaussianMap            -> gaussians/{mean, cov, sem, opacity, hits, last_seen, valid, dropped, frame}
    GaussianRender         -> gaussian_obs (4, 10, 10): depth, fruit, flexible, rigid
    ProprioState           -> proprio (25,)
    FlattenObservation + CatTensors + ExcludeTransform -> observation (425,)

Every key is a constructor argument (defaults from docs/interfaces.md), so the transforms work on
any env, or offline on a TensorDict (``transform(td)``), with any leading batch dims.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs.transforms import CatTensors, ExcludeTransform, FlattenObservation, Transform

from pushavoid_trl.conventions.camera import check_rigid_transform
from pushavoid_trl.conventions.classes import FLEXIBLE, NUM_CLASSES, RIGID
from pushavoid_trl.gaussians.geometry import estimate_fruit_center, min_distance_to_classes
from pushavoid_trl.gaussians.map import MAP_KEYS, GaussianMapConfig, empty_map, update_map
from pushavoid_trl.gaussians.render import RenderConfig, pool_render, render_gaussians
from pushavoid_trl.perception.segmenter import Segmenter, SegmenterNoise, SimSegmenter

MJ_OBJ_GEOM = 5  # mujoco.mjtObj.mjOBJ_GEOM, for (H, W, 2) [objid, objtype] segmentation images

PROPRIO_SLOTS: dict[str, slice] = {
    "ee_pos": slice(0, 3),  # arm/ee_pos, world, m
    "ee_quat": slice(3, 7),  # arm/ee_quat, wxyz
    "joint_vel": slice(7, 11),  # arm/joint_vel
    "fruit_pos": slice(11, 14),  # fruit centre from the map (sphere fit), world, m; 0 if unseen
    "gripper": slice(14, 15),  # gripper/state, 0 open .. 1 closed
    "d_rigid": slice(15, 16),  # min distance ee -> rigid Gaussians, clipped to d_max
    "d_soft": slice(16, 17),  # min distance ee -> flexible Gaussians, clipped to d_max
    "phase": slice(17, 21),  # task/phase one-hot (Observation, Approach, Grasping, Placing)
    "fruit_visible": slice(21, 22),  # 1 if the map holds fruit evidence
    "fruit_rel": slice(22, 25),  # fruit_pos - ee_pos (the paper's "relative position"); 0 if unseen
}
PROPRIO_DIM = 25


def _key_str(key: NestedKey) -> str:
    return "/".join(key) if isinstance(key, tuple) else str(key)


def _get(td: TensorDictBase, key: NestedKey, who: str) -> torch.Tensor:
    val = td.get(key, None)
    if val is None:
        raise KeyError(f"{who}: key '{_key_str(key)}' not found in the tensordict (keys: {list(td.keys(True, True))})")
    return val


def _geom_ids(seg: torch.Tensor, depth_shape: torch.Size, key: NestedKey) -> torch.Tensor:
    """(…, H, W) geom ids from either (…, H, W) ids or MuJoCo's (…, H, W, 2) [objid, objtype]."""
    if seg.shape == depth_shape:
        return seg.long()
    if seg.shape == (*depth_shape, 2):
        return torch.where(seg[..., 1] == MJ_OBJ_GEOM, seg[..., 0].long(), torch.full_like(seg[..., 0].long(), -1))
    raise ValueError(
        f"'{_key_str(key)}' has shape {tuple(seg.shape)}; expected {tuple(depth_shape)} (geom ids) "
        f"or {(*depth_shape, 2)} ([objid, objtype])"
    )


def _reset_mask(tensordict: TensorDictBase | None, batch_size: torch.Size) -> torch.Tensor | None:
    if tensordict is None:
        return None
    mask = tensordict.get("_reset", None)
    if mask is None:
        return None
    mask = mask.reshape(*batch_size, -1).any(-1) if len(batch_size) else mask.reshape(-1).any()
    return mask


def _as_tuple(key: NestedKey) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)


class SemanticProbabilities(Transform):
    """camera/depth + camera/segmentation (+ rgb) -> camera/sem_probs (…, H, W, 4) via a ``Segmenter``.

    When the segmenter models depth noise (``SimSegmenter`` with ``depth_noise_scale > 0``), the
    corrupted depth replaces ``depth_key`` in place, so the map sees the same noisy frame that the
    detector saw. Spec: one new Bounded [0, 1] entry of the depth spec's shape + (4,).
    """

    def __init__(
        self,
        segmenter: Segmenter,
        depth_key: NestedKey = ("camera", "depth"),
        segmentation_key: NestedKey = ("camera", "segmentation"),
        out_key: NestedKey = ("camera", "sem_probs"),
        rgb_key: NestedKey | None = None,
        corrupt_depth: bool = True,
    ) -> None:
        in_keys = [depth_key, segmentation_key] + ([rgb_key] if rgb_key is not None else [])
        out_keys = [out_key] + ([depth_key] if corrupt_depth else [])
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.segmenter = segmenter
        self.depth_key, self.segmentation_key, self.out_key, self.rgb_key = depth_key, segmentation_key, out_key, rgb_key
        self.corrupt_depth = corrupt_depth

    def _call(self, next_tensordict: TensorDictBase, envs: list[int] | None = None) -> TensorDictBase:
        depth = _get(next_tensordict, self.depth_key, type(self).__name__)
        seg = _get(next_tensordict, self.segmentation_key, type(self).__name__)
        # a depth in integer millimetres or a boolean mask would otherwise be read as metres, silently
        if not depth.is_floating_point():
            raise TypeError(f"{'/'.join(_as_tuple(self.depth_key))} must be floating point depth in metres, "
                            f"got dtype {depth.dtype}")
        if depth.dtype != torch.float32:
            depth = depth.float()
        if seg.is_floating_point() or seg.dtype == torch.bool or seg.is_complex():
            raise TypeError(f"{'/'.join(_as_tuple(self.segmentation_key))} must hold integer geom ids, "
                            f"got dtype {seg.dtype}")
        rgb = _get(next_tensordict, self.rgb_key, type(self).__name__) if self.rgb_key is not None else None
        ids = _geom_ids(seg, depth.shape, self.segmentation_key)
        # a segmenter with one generator per env (batched env) is told which envs the batch holds
        kw = {} if getattr(self.segmenter, "generators", None) is None else {"envs": envs}
        probs = self.segmenter(depth, rgb, ids, **kw)
        next_tensordict.set(self.out_key, probs.to(torch.float32))
        if self.corrupt_depth:
            next_tensordict.set(self.depth_key, self.segmenter.corrupt_depth(depth, **kw))
        return next_tensordict

    def forward(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(next_tensordict)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        out = self._call(next_tensordict)
        if getattr(self.segmenter, "generators", None) is not None:
            self._last = out.select(*self.out_keys).clone()  # for partial resets
        return out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        bs = tensordict_reset.batch_size
        mask = _reset_mask(tensordict, bs)
        last = getattr(self, "_last", None)
        if (mask is None or bool(mask.all()) or not len(bs) or last is None or last.batch_size != bs
                or getattr(self.segmenter, "generators", None) is None):
            out = self._call(tensordict_reset)
        else:
            # partial reset of a batched env: only the reset envs draw noise (as their single env would);
            # the others keep this step's frame
            idx = mask.nonzero(as_tuple=True)[0]
            out = tensordict_reset
            if idx.numel():
                sub = self._call(tensordict_reset[idx].select(*self.in_keys).clone(), envs=idx.tolist())
                merged = last.clone()
                merged[idx] = sub.select(*self.out_keys)
            else:
                merged = last
            out.update(merged)
        if getattr(self.segmenter, "generators", None) is not None:
            self._last = out.select(*self.out_keys).clone()
        return out

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        dspec = observation_spec[self.depth_key]
        observation_spec[self.out_key] = Bounded(
            low=0.0, high=1.0, shape=(*dspec.shape, NUM_CLASSES), dtype=torch.float32, device=dspec.device
        )
        return observation_spec


class GaussianMap(Transform):
    """Maintains the semantic Gaussian map (Algorithm A1 + pruning + eviction) per env.

    The map lives in the transform (``self.map``, batch dims of the env) and is written to the
    tensordict under ``map_key`` after every reset and step. It is not read back from the
    tensordict: a 16,384-slot map is about 1.4 MB per env and step, so rollouts and replay buffers
    may exclude ``gaussians/*`` (``ExcludeTransform``) without breaking the map. Reset: the envs
    flagged in ``_reset`` (all on a plain reset) start from an empty map and integrate their reset
    frame. ``camera/pose`` is validated with ``check_rigid_transform`` on every frame.
    """

    def __init__(
        self,
        cfg: GaussianMapConfig = GaussianMapConfig(),
        depth_key: NestedKey = ("camera", "depth"),
        sem_probs_key: NestedKey = ("camera", "sem_probs"),
        pose_key: NestedKey = ("camera", "pose"),
        intrinsics_key: NestedKey = ("camera", "intrinsics"),
        map_key: NestedKey = "gaussians",
        seed: int = 0,
        num_envs: int | None = None,
    ) -> None:
        mk = (map_key,) if isinstance(map_key, str) else tuple(map_key)
        super().__init__(
            in_keys=[depth_key, sem_probs_key, pose_key, intrinsics_key],
            out_keys=[(*mk, k) for k in MAP_KEYS],
        )
        self.cfg = cfg
        self.depth_key, self.sem_probs_key, self.pose_key, self.intrinsics_key = (
            depth_key, sem_probs_key, pose_key, intrinsics_key,
        )
        self.map_key = mk
        self.generator = torch.Generator()
        # batched env: env i subsamples with its own generator seeded seed + i (as a single env seeded so)
        self.generators = None if num_envs is None else [torch.Generator() for _ in range(int(num_envs))]
        self.set_seed(seed)
        self.map: TensorDictBase | None = None

    def set_seed(self, seed: int) -> None:
        """Seeds the voxel subsampling (the only random choice of the update)."""
        self.generator.manual_seed(int(seed))
        for i, g in enumerate(self.generators or ()):
            g.manual_seed(int(seed) + i)

    def _inputs(self, td: TensorDictBase):
        who = type(self).__name__
        depth = _get(td, self.depth_key, who)
        probs = _get(td, self.sem_probs_key, who)
        pose = _get(td, self.pose_key, who)
        K = _get(td, self.intrinsics_key, who)
        check_rigid_transform(pose, name=_key_str(self.pose_key))
        if K.shape[-2:] != (3, 3) or not torch.isfinite(K).all() or (K[..., 0, 0] <= 0).any() or (K[..., 1, 1] <= 0).any():
            raise ValueError(f"'{_key_str(self.intrinsics_key)}' must be finite (…, 3, 3) with fx, fy > 0, got shape {tuple(K.shape)}")
        return depth, probs, pose, K

    def _update(self, td: TensorDictBase, prior: TensorDictBase, envs: list[int] | None = None) -> TensorDictBase:
        depth, probs, pose, K = self._inputs(td)
        if self.generators is None:
            gen = self.generator
        else:
            gen = [self.generators[i] for i in (range(len(self.generators)) if envs is None else envs)]
        return update_map(prior, depth.float(), probs.float(), pose.float(), K.float(), self.cfg, gen)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        bs = next_tensordict.batch_size
        if self.map is None:
            self.map = empty_map(bs, self.cfg.capacity, device=next_tensordict.device)
        elif self.map.batch_size != bs:
            raise ValueError(
                f"GaussianMap holds a map of batch size {tuple(self.map.batch_size)} but got a tensordict of "
                f"batch size {tuple(bs)}; reset the env or call reset_map({tuple(bs)}) first"
            )
        self.map = self._update(next_tensordict, self.map)
        next_tensordict.set(self.map_key, self.map)
        return next_tensordict

    forward = _call

    def reset_map(self, batch_size: torch.Size | Sequence[int] = ()) -> None:
        """Forget everything (for offline use; env resets call this through ``_reset``)."""
        self.map = empty_map(torch.Size(batch_size), self.cfg.capacity)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        bs = tensordict_reset.batch_size
        mask = _reset_mask(tensordict, bs)
        fresh = empty_map(bs, self.cfg.capacity, device=tensordict_reset.device)
        if self.map is None or self.map.batch_size != bs or mask is None or bool(mask.all()):
            self.map = self._update(tensordict_reset, fresh)
        elif not len(bs):
            self.map = self._update(tensordict_reset, fresh) if bool(mask) else self.map
        else:
            # partial reset: only the flagged envs restart (and draw subsampling noise); the others keep
            # their map untouched
            idx = mask.nonzero(as_tuple=True)[0]
            if idx.numel():
                new = self._update(tensordict_reset[idx], fresh[idx], envs=idx.tolist())
                self.map = self.map.clone()
                self.map[idx] = new
        tensordict_reset.set(self.map_key, self.map)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        bs = observation_spec.shape
        n = self.cfg.capacity
        dev = observation_spec.device
        observation_spec[self.map_key] = Composite(
            mean=Unbounded(shape=(*bs, n, 3), dtype=torch.float32, device=dev),
            cov=Unbounded(shape=(*bs, n, 3, 3), dtype=torch.float32, device=dev),
            sem=Bounded(low=0.0, high=1.0, shape=(*bs, n, NUM_CLASSES), dtype=torch.float32, device=dev),
            opacity=Bounded(low=0.0, high=1.0, shape=(*bs, n), dtype=torch.float32, device=dev),
            hits=Unbounded(shape=(*bs, n), dtype=torch.int64, device=dev),
            last_seen=Unbounded(shape=(*bs, n), dtype=torch.int64, device=dev),
            valid=Binary(shape=(*bs, n), dtype=torch.bool, device=dev),
            dropped=Unbounded(shape=(*bs, 1), dtype=torch.int64, device=dev),
            frame=Unbounded(shape=(*bs, 1), dtype=torch.int64, device=dev),
            shape=bs,
            device=dev,
        )
        return observation_spec


class GaussianRender(Transform):
    """Splats the map from the current camera -> ``out_key`` (…, 4, 10, 10) (depth, fruit, flexible,
    rigid), rendered at ``cfg.work_hw`` and area-pooled. ``full_key`` (optional) also stores the
    working-resolution image plus coverage, (…, 5, Hw, Ww), for inspection and tests."""

    def __init__(
        self,
        cfg: RenderConfig = RenderConfig(),
        map_key: NestedKey = "gaussians",
        pose_key: NestedKey = ("camera", "pose"),
        intrinsics_key: NestedKey = ("camera", "intrinsics"),
        depth_key: NestedKey = ("camera", "depth"),
        out_key: NestedKey = "gaussian_obs",
        full_key: NestedKey | None = None,
    ) -> None:
        mk = (map_key,) if isinstance(map_key, str) else tuple(map_key)
        in_keys = [(*mk, k) for k in ("mean", "cov", "sem", "opacity", "valid")] + [pose_key, intrinsics_key, depth_key]
        super().__init__(in_keys=in_keys, out_keys=[out_key] + ([full_key] if full_key is not None else []))
        self.cfg = cfg
        self.map_key, self.pose_key, self.intrinsics_key, self.depth_key = mk, pose_key, intrinsics_key, depth_key
        self.out_key, self.full_key = out_key, full_key

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        who = type(self).__name__
        g = _get(next_tensordict, self.map_key, who)
        pose = _get(next_tensordict, self.pose_key, who)
        check_rigid_transform(pose, name=_key_str(self.pose_key))
        K = _get(next_tensordict, self.intrinsics_key, who)
        hw = tuple(_get(next_tensordict, self.depth_key, who).shape[-2:])
        full, cover = render_gaussians(
            g["mean"], g["cov"], g["sem"], g["opacity"], g["valid"], pose.float(), K.float(), hw, self.cfg
        )
        next_tensordict.set(self.out_key, pool_render(full, cover, self.cfg))
        if self.full_key is not None:
            next_tensordict.set(self.full_key, torch.cat([full, cover[..., None, :, :]], dim=-3))
        return next_tensordict

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        bs = observation_spec.shape
        dev = observation_spec.device
        observation_spec[self.out_key] = Unbounded(shape=(*bs, 4, *self.cfg.out_hw), dtype=torch.float32, device=dev)
        if self.full_key is not None:
            observation_spec[self.full_key] = Unbounded(shape=(*bs, 5, *self.cfg.work_hw), dtype=torch.float32, device=dev)
        return observation_spec


def _compact_valid(mean: torch.Tensor, sem: torch.Tensor, opacity: torch.Tensor, valid: torch.Tensor):
    """The valid slots of (…, N, ·) map tensors gathered to the front of (…, K, ·), K = the most valid slots of
    any env (padding invalid). The queries then touch a few hundred Gaussians instead of all 16,384 slots; an
    invalid slot weighs nothing in them, so the result is the same up to float summation order."""
    lead, n = valid.shape[:-1], valid.shape[-1]
    b = max(1, int(lead.numel()))
    v = valid.reshape(b, n)
    counts = v.sum(1)
    k = max(1, int(counts.max())) if n else 0
    if n == 0 or k >= n:
        return mean, sem, opacity, valid
    eb, en = v.nonzero(as_tuple=True)
    rank = torch.arange(eb.numel(), device=v.device) - (torch.cumsum(counts, 0) - counts).index_select(0, eb)
    idx = torch.zeros(b, k, dtype=torch.long, device=v.device)
    idx[eb, rank] = en
    vk = torch.zeros(b, k, dtype=torch.bool, device=v.device)
    vk[eb, rank] = True
    flat = (idx + torch.arange(b, device=v.device)[:, None] * n).reshape(-1)

    def gather(x: torch.Tensor) -> torch.Tensor:
        tail = x.shape[len(lead) + 1:]
        return x.reshape(b * n, *tail).index_select(0, flat).reshape(*lead, k, *tail)

    return gather(mean), gather(sem), gather(opacity), vk.reshape(*lead, k)


class ProprioState(Transform):
    """-> ``proprio`` (…, 25), slots in :data:`PROPRIO_SLOTS`:

    ee pos (3), ee quat wxyz (4), joint velocities (4), fruit centre from the fruit Gaussians (3,
    sphere fit, see :func:`estimate_fruit_center`; never privileged state), gripper state (1),
    d_rigid (1) and d_soft (1) (distance from the ee to the nearest rigid / flexible Gaussian,
    clipped to ``d_max``), phase one-hot (4), fruit-visible flag (1), fruit position relative to
    the ee (3). The map-derived slots are finite by construction (unseen fruit: zeros and flag 0;
    empty map: d = d_max). Non-finite env inputs (a diverged physics step, which the env flags in
    ``info/diverged``) are replaced by 0 (+-d_max for inf) so that ``observation`` is never NaN.
    """

    def __init__(
        self,
        map_key: NestedKey = "gaussians",
        ee_pos_key: NestedKey = ("arm", "ee_pos"),
        ee_quat_key: NestedKey = ("arm", "ee_quat"),
        joint_vel_key: NestedKey = ("arm", "joint_vel"),
        gripper_key: NestedKey = ("gripper", "state"),
        phase_key: NestedKey = ("task", "phase"),
        out_key: NestedKey = "proprio",
        d_max: float = 1.0,
        num_phases: int = 4,
        fruit_radius_range: tuple[float, float] = (0.015, 0.08),
    ) -> None:
        mk = (map_key,) if isinstance(map_key, str) else tuple(map_key)
        in_keys = [(*mk, k) for k in ("mean", "sem", "opacity", "valid")] + [
            ee_pos_key, ee_quat_key, joint_vel_key, gripper_key, phase_key,
        ]
        super().__init__(in_keys=in_keys, out_keys=[out_key])
        if num_phases != 4:
            raise ValueError(f"ProprioState: the 25 slots hold a 4-phase one-hot, got num_phases={num_phases}")
        self.map_key = mk
        self.ee_pos_key, self.ee_quat_key, self.joint_vel_key = ee_pos_key, ee_quat_key, joint_vel_key
        self.gripper_key, self.phase_key, self.out_key = gripper_key, phase_key, out_key
        self.d_max, self.num_phases, self.fruit_radius_range = float(d_max), num_phases, fruit_radius_range

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        who = type(self).__name__
        g = _get(next_tensordict, self.map_key, who)
        parts = {}
        for name, key, n in (
            ("ee_pos", self.ee_pos_key, 3),
            ("ee_quat", self.ee_quat_key, 4),
            ("joint_vel", self.joint_vel_key, 4),
            ("gripper", self.gripper_key, 1),
        ):
            v = _get(next_tensordict, key, who).float()
            if v.shape[-1] != n:
                raise ValueError(f"{who}: '{_key_str(key)}' must end in dim {n}, got shape {tuple(v.shape)}")
            parts[name] = v
        phase = _get(next_tensordict, self.phase_key, who).long()
        if phase.shape[-1] != 1 or (phase < 0).any() or (phase >= self.num_phases).any():
            raise ValueError(f"{who}: '{_key_str(self.phase_key)}' must be (…, 1) in [0, {self.num_phases}), got {phase.flatten()[:8].tolist()}")
        mean, sem, op, valid = _compact_valid(g["mean"], g["sem"], g["opacity"], g["valid"])
        fruit, seen = estimate_fruit_center(mean, sem, op, valid, self.fruit_radius_range)
        ee = parts["ee_pos"]
        d = min_distance_to_classes(ee, mean, sem, op, valid, (RIGID, FLEXIBLE), self.d_max)
        d_rigid, d_soft = d[..., 0], d[..., 1]
        seen_f = seen.float()[..., None]
        out = torch.cat(
            [
                ee,
                parts["ee_quat"],
                parts["joint_vel"],
                fruit,
                parts["gripper"],
                d_rigid[..., None],
                d_soft[..., None],
                F.one_hot(phase[..., 0], self.num_phases).float(),
                seen_f,
                (fruit - ee) * seen_f,
            ],
            dim=-1,
        )
        if out.shape[-1] != PROPRIO_DIM:  # guards the slot table against edits
            raise RuntimeError(f"proprio has {out.shape[-1]} entries, expected {PROPRIO_DIM}")
        next_tensordict.set(self.out_key, torch.nan_to_num(out, nan=0.0, posinf=self.d_max, neginf=-self.d_max))
        return next_tensordict

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        bs = observation_spec.shape
        observation_spec[self.out_key] = Unbounded(shape=(*bs, PROPRIO_DIM), dtype=torch.float32, device=observation_spec.device)
        return observation_spec


def make_perception_transforms(
    geom_classes: torch.Tensor,
    map_cfg: GaussianMapConfig = GaussianMapConfig(),
    render_cfg: RenderConfig = RenderConfig(),
    noise: SegmenterNoise | None = None,
    seed: int = 0,
    observation_key: NestedKey = "observation",
    num_envs: int | None = None,
) -> list[Transform]:
    """The perception chain with the interfaces.md keys: append these to the raw env, in order.

    ``noise=None`` uses the mild :class:`SegmenterNoise` defaults; ``SegmenterNoise.off()`` gives
    exact one-hot classes and clean depth. The segmenter and the map draw from separate generators
    seeded from ``seed``; with ``num_envs`` (a batched env of batch size (num_envs,)) env i draws from its own,
    seeded as a single env of seed ``seed + i`` would be.
    """
    flat_key = "gaussian_obs_flat"  # scratch key, removed at the end of the chain
    return [
        SemanticProbabilities(SimSegmenter(geom_classes, noise, seed=seed, num_envs=num_envs)),
        GaussianMap(map_cfg, seed=seed + 1, num_envs=num_envs),
        GaussianRender(render_cfg),
        ProprioState(),
        FlattenObservation(-3, -1, in_keys=["gaussian_obs"], out_keys=[flat_key]),
        CatTensors(in_keys=[flat_key, "proprio"], out_key=observation_key, del_keys=False, sort=False),
        ExcludeTransform(flat_key),
    ]
