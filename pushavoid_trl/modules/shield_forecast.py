"""What the pipeline's shield would execute, forecast on the expert's rehearsal copy.

The expert's lookahead rehearses its plans on a camera-less copy of the bare env (``PushAndGraspExpert.rehearse``).
Through the full pipeline a shield stands between the expert and the env and overrides the moves that come near
rigid geometry. Session 28 measured what a forecast without it costs: the shield blocked 4 of ``hybrid``'s 11
near-fruit plans, and their re-plans trapped 20-157 steps (docs/expert.md). A :class:`ShieldForecast` runs that
very shield's mask on the copy (``ShieldMask.compute_mask``: the same look-ahead, capsules, pad, inflation and
margins), then the pipeline's gripper no-op mask where it has one, and the same masked argmax of the expert's
graded preference, so that a rehearsal reports what the shielded expert would do.

The obstacles are the copy's rigid capsules as Gaussians
(:func:`~pushavoid_trl.gaussians.ground_truth.capsule_gaussians`, envelopes grown by ``pad``: a perceived
surface's Gaussians stand a few mm out of it), plus the rigid obstacles of the perceived map the pipeline holds
when the rehearsal starts (a flexible branch that the noisy detector fused as rigid masks moves as a rigid one
would). With ``seen_only`` the truth counts only near what that map holds as rigid, as if the pipeline's map
learnt nothing more: a blind forecast, in which a plan that relies on the shield masking a branch the map does not
hold shows its rigid contact (the expert's blind check, ``ExpertConfig.forecast_blind_check``). The mask is
computed only where the arm could be masked at all: a capsule about the TCP's radial line that holds all of the
robot's shield capsules (:func:`arm_envelope`) must come within the look-ahead's reach of an obstacle. Elsewhere
every primitive is feasible, as the shield would find, at a fraction of its cost (its look-ahead IK is most of a
rehearsal step's time). It stays a forecast: the perceived map goes on changing as the
arm moves, and the no-op mask's stall counts start afresh with each rehearsal.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Categorical
from torchrl.envs import Compose, EnvBase, Transform, TransformedEnv

from pushavoid_trl.conventions.classes import RIGID
from pushavoid_trl.gaussians.collision import gaussian_bounding_radii
from pushavoid_trl.gaussians.ground_truth import capsule_gaussians, capsule_segments
from pushavoid_trl.geometry import closest_segment_points
from pushavoid_trl.kinematics import STEP
from pushavoid_trl.transforms.gripper_mask import GripperNoOpMask
from pushavoid_trl.transforms.shield import ActionShield, MaskedArgmax

__all__ = ["ShieldForecast", "arm_envelope", "pipeline_shield"]

ENVELOPE_SAMPLES = 64  # random arm configurations (x 2 closures) the envelope is measured on
ENVELOPE_SLACK = 0.01  # m added to the envelope test: configurations between the samples, the IK's lag
FORECAST_PAD = 0.005  # m the ground-truth envelopes grow by: the perceived map's stand 3-5 mm out of a surface
                      # (hybrid seeds 4 and 14: at 0 the forecast allowed 2 and 26 of the moves the pipeline's
                      # shield masked, at 5 mm none)
SEEN_DISTANCE = 0.02  # m: a ground-truth Gaussian counts as seen where a perceived rigid obstacle's mean lies within
                      # its envelope's extent plus this (a surface Gaussian stands at the capsule's radius from the
                      # axis Gaussians, which lie a spacing apart)
MOTION_BOUND = 1.5  # a robot point moves at most this many times the TCP's look-ahead travel (yaw swings the
                    # fingertips a few cm beyond the TCP's radius; the forearm lies inside it)


def _flat(transform: Transform):
    """``transform`` and the parts of any plain ``Compose`` in it (a composed shield counts as one transform)."""
    if isinstance(transform, Compose) and not isinstance(transform, ActionShield):
        for part in transform:
            yield from _flat(part)
    else:
        yield transform


def _pipeline_transforms(env: EnvBase):
    """Every transform of ``env``'s ``TransformedEnv`` layers, outermost layer first."""
    while isinstance(env, TransformedEnv):
        yield from _flat(env.transform)
        env = env.base_env


def pipeline_shield(env: EnvBase) -> tuple[ActionShield, GripperNoOpMask | None] | None:
    """The enabled shield in ``env``'s transforms and the gripper no-op mask beside it (or None), or None: the
    bare env, or a pipeline with the shield off."""
    shield = gripper = None
    for t in _pipeline_transforms(env):
        if isinstance(t, ActionShield) and t.enabled and shield is None:
            shield = t
        elif isinstance(t, GripperNoOpMask) and gripper is None:
            gripper = t
    return (shield, gripper) if shield is not None else None


def arm_envelope(kin, capsule_model, seed: int = 0) -> tuple[float, float, float]:
    """``(lo, hi, radius)``: the capsule about the TCP's radial line (from ``lo`` to ``hi`` m along it) that holds
    every robot capsule of ``capsule_model`` (padded as the shield pads them) at both gripper closures, measured on
    ``ENVELOPE_SAMPLES`` seeded configurations within the joint ranges. For the RPPR arm the capsules are fixed
    in the wrist frame and the TCP sits on the wrist's roll axis, so the envelope does not depend on the pose."""
    gen = torch.Generator().manual_seed(seed)
    q = kin.lower + (kin.upper - kin.lower) * torch.rand(ENVELOPE_SAMPLES, 4, generator=gen, dtype=kin.dtype)
    tcp = kin.ee_pose(q)[..., :3, 3]
    u = torch.stack([torch.cos(q[:, 0]), torch.sin(q[:, 0]), torch.zeros_like(q[:, 0])], -1)
    lo, hi, radius = math.inf, -math.inf, 0.0
    for closure in (0.0, 1.0):
        configs = torch.cat([q, torch.full((ENVELOPE_SAMPLES, 1), closure, dtype=kin.dtype)], -1)
        a, b, r = capsule_model(configs)
        for end in (a, b):
            rel = end - tcp[:, None]
            axial = (rel * u[:, None]).sum(-1)
            perp = (rel - axial[..., None] * u[:, None]).norm(dim=-1) + torch.as_tensor(r, dtype=kin.dtype)
            lo, hi = min(lo, float(axial.min())), max(hi, float(axial.max()))
            radius = max(radius, float(perp.max()))
    return lo, hi, radius


class ShieldForecast:
    """The masked choice ``shield`` (with ``gripper_mask`` after it, as the pipeline has them) would make on a
    rehearsal copy's state; :meth:`begin` once per rehearsal, then one call per step."""

    def __init__(self, shield: ActionShield, gripper_mask: GripperNoOpMask | None = None, pad: float = FORECAST_PAD,
                 perceived: bool = True, seen_only: bool = False) -> None:
        if not shield.enabled:
            raise ValueError("ShieldForecast: the shield is disabled (an unshielded pipeline has nothing to forecast)")
        if not pad >= 0:
            raise ValueError(f"ShieldForecast: pad must be >= 0 m, got {pad}")
        self.shield, self.gripper_mask, self.pad, self.perceived = shield, gripper_mask, float(pad), bool(perceived)
        self.seen_only = bool(seen_only)
        mask = shield.mask
        self.argmax = MaskedArgmax(mask.num_actions, mask_key=mask.mask_key, margin_key=mask.margin_key,
                                   action_mode=shield.argmax.action_mode)
        self.argmax._set_inner(Categorical(mask.num_actions), torch.Size([]))  # the orchard's index action
        self._envelope = arm_envelope(shield.predictor.kin, mask.capsule_model)
        horizon = shield.predictor.horizon * shield.predictor.step
        self._reach = MOTION_BOUND * horizon + mask.cache_margin + ENVELOPE_SLACK  # m the mask could look ahead
        self.computed = self.steps = 0  # masks computed, steps forecast (since construction)
        self._map: dict[str, torch.Tensor] | None = None
        self._prev: TensorDict | None = None
        self._executed: int | None = None
        self._perceived: dict[str, torch.Tensor] | None = None

    @property
    def map_keys(self) -> list:
        """The pipeline's map entries :meth:`observe` reads (the shield's own keys)."""
        return [k for k in self.shield.mask.map_keys.values() if k is not None]

    def observe(self, td) -> None:
        """Hold the perceived map of the pipeline's current state (one env's ``td``), for the next :meth:`begin`."""
        keys = {n: k for n, k in self.shield.mask.map_keys.items() if k is not None}
        self._perceived = {n: td.get(k) for n, k in keys.items()} if all(k in td.keys(True) for k in keys.values()) \
            else None

    def _perceived_obstacles(self) -> dict[str, torch.Tensor] | None:
        """The held perceived map's Gaussians that the shield counts as rigid obstacles (a copy), or None."""
        m, mask = self._perceived, self.shield.mask
        if m is None:
            return None
        keep = m["valid"] & (m["sem"][..., mask.rigid_class] > mask.rigid_threshold)
        if mask.min_hits > 1 and "hits" in m:
            keep = keep & (m["hits"] >= mask.min_hits)
        if mask.min_opacity > 0 and "opacity" in m:
            keep = keep & (m["opacity"] >= mask.min_opacity)
        return {n: v[keep].clone() for n, v in m.items()}

    @classmethod
    def of(cls, env: EnvBase) -> "ShieldForecast | None":
        """The forecast of :func:`pipeline_shield`'s shield and gripper no-op mask, or None where it finds none."""
        found = pipeline_shield(env)
        return cls(*found) if found is not None else None

    def begin(self, physics, geom_classes: np.ndarray) -> None:
        """A rehearsal starts on ``physics`` (the copy): map its rigid geoms (they do not move), their envelopes
        grown by ``pad``, and with ``perceived`` also the rigid obstacles of the perceived map last observed (what
        the pipeline's shield sees that is not there: a flexible branch's Gaussians the noisy detector fused as
        rigid). With ``seen_only``, the truth only where the perceived map has seen it (:meth:`_seen`): the
        pipeline's shield is blind to the rest when the rehearsal starts. Forget the previous rehearsal's gripper
        stall."""
        spacing, k = 0.03, self.shield.mask.k_sigma  # spacing: the last Gaussians' envelope ends this beyond a capsule
        obstacles = capsule_gaussians(physics, geom_classes, spacing=spacing, k=k, classes=(RIGID,), pad=self.pad)
        start, end, radius = capsule_segments(physics, geom_classes, classes=(RIGID,))
        axis = (end - start) / np.maximum(np.linalg.norm(end - start, axis=-1, keepdims=True), 1e-12)
        start, end, radius = start - spacing * axis, end + spacing * axis, radius + self.pad
        seen = self._perceived_obstacles() if self.perceived or self.seen_only else None
        if self.seen_only:
            obstacles["valid"] = obstacles["valid"] & self._seen(obstacles, seen, k)
        if self.perceived and seen is not None and len(seen["mean"]):
            obstacles = {n: torch.cat([v, seen[n].to(v.dtype)]) for n, v in obstacles.items()}
            centre = seen["mean"].double().numpy()  # each Gaussian as the ball that holds its k-sigma envelope
            extent = gaussian_bounding_radii(seen["cov"].double(), k).numpy()
            start, end, radius = (np.concatenate([start, centre]), np.concatenate([end, centre]),
                                  np.concatenate([radius, extent]))
        self._map, self._rigid = obstacles, (start, end, radius)
        self._prev, self._executed = None, None

    @staticmethod
    def _seen(truth: dict[str, torch.Tensor], seen: dict[str, torch.Tensor] | None, k: float) -> torch.Tensor:
        """Which ground-truth Gaussians a perceived rigid obstacle in ``seen`` lies near: within the truth
        Gaussian's k-sigma extent plus SEEN_DISTANCE. None or an empty map: none of them."""
        if seen is None or not len(seen["mean"]):
            return torch.zeros_like(truth["valid"])
        extent = gaussian_bounding_radii(truth["cov"].double(), k)
        gap = torch.cdist(truth["mean"].double(), seen["mean"].double()).amin(-1)
        return gap <= extent + SEEN_DISTANCE

    def _near_rigid(self, tcp: np.ndarray, yaw: float) -> bool:
        """Whether the arm's envelope comes within the mask's look-ahead reach of a rigid capsule."""
        start, end, radius = self._rigid
        if not len(radius):
            return False
        lo, hi, r_env = self._envelope
        u = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        # the obstacles first: a perceived Gaussian is a zero-length segment, which the first argument may be
        _, _, d = closest_segment_points(start, end, (tcp + lo * u)[None], (tcp + hi * u)[None])
        return bool((d - radius - r_env).min() <= self._reach)

    def __call__(self, obs: dict, index: int, preference: torch.Tensor) -> int:
        """The primitive the shield would execute when the expert chooses ``index`` with ``preference`` (its graded
        vector) in the copy's composer observation ``obs``."""
        if self._map is None:
            raise RuntimeError("ShieldForecast: call begin() on the rehearsal copy first")
        f = lambda name: torch.as_tensor(np.asarray(obs[name], dtype=np.float32))  # noqa: E731
        td = TensorDict({"arm": {"joint_pos": f("arm/joint_pos"), "ee_pos": f("arm/ee_pos"),
                                 "ee_quat": f("arm/ee_quat")},
                         "gripper": {"state": f("arm/gripper/state").reshape(1)},
                         "task": {"phase": torch.as_tensor(obs["task/phase"], dtype=torch.int64).reshape(1)}},
                        batch_size=[])
        self.steps += 1
        if self._near_rigid(np.asarray(obs["arm/ee_pos"], float).reshape(3),
                            float(np.asarray(obs["arm/joint_pos"]).reshape(-1)[0])):
            td.set("gaussians", dict(self._map))  # only the mask reads the map
            mask, margin, _ = self.shield.compute_mask(td)
            self.computed += 1
        else:  # out of the look-ahead's reach of every rigid capsule: the shield would mask nothing
            mask = torch.ones(self.shield.mask.num_actions, dtype=torch.bool)
            margin = torch.full((self.shield.mask.num_actions,), math.inf)
        td.set(self.argmax.mask_key, mask)
        td.set(self.argmax.margin_key, margin.float())
        if self.gripper_mask is not None:
            if self._prev is None:
                self.gripper_mask._call(td)  # a fresh episode: the closure thresholds only
            else:
                td.set(self.gripper_mask.index_key, torch.tensor([self._executed]))
                self.gripper_mask._step(self._prev, td)
        action = preference if self.argmax.action_mode == "preference" else torch.tensor(index)
        td.set(self.argmax.action_key, action)
        self.argmax._inv_call(td)
        self._executed = int(td.get(self.argmax.action_key))
        self._prev = td
        return self._executed
