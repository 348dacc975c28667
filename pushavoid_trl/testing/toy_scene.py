"""A point (sphere) robot among Gaussian obstacles: the toy scene the action shield is tested and benchmarked on.

The robot is a ball of radius ``robot_radius`` that moves by the 8 primitives of the contract
(0 +x, 1 -x, 2 +y, 3 -y, 4 +z, 5 -z, 6 open, 7 close; moves of ``step`` m, gripper primitives only change the
gripper state and through it the task phase). Its observation carries a fixed semantic Gaussian map with the
same keys and shapes as the project's ``GaussianMap`` (``gaussians/mean, cov, sem, opacity, valid``).

Ground truth is independent of the shield's geometry: ``info/rigid_contact`` is set when the robot's ball meets the
exact k-sigma ellipsoid of a rigid Gaussian (true point-to-ellipsoid distance, by bisection on the secular
equation), not the shield's inflated-covariance test.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from pushavoid_trl.conventions.classes import BACKGROUND, FLEXIBLE, NUM_CLASSES, RIGID

__all__ = ["PointRobotGaussianEnv", "PointRobotPredictor", "PointRobotCapsules", "ball_ellipsoid_distance", "MOVES"]

#: unit displacement of each primitive (the two gripper primitives do not move)
MOVES = torch.tensor(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0, 0, 0], [0, 0, 0]],
    dtype=torch.float32,
)
OPEN, CLOSE = 6, 7


def ball_ellipsoid_distance(
    p: torch.Tensor, mean: torch.Tensor, eigval: torch.Tensor, eigvec: torch.Tensor, k: float, iters: int = 40
) -> torch.Tensor:
    """Euclidean distance from points to the solid ellipsoids ``{x : (x-mu)^T Sigma^-1 (x-mu) <= k^2}`` (0 inside).

    Args: p ``(..., 3)``; mean ``(N, 3)``; eigval ``(N, 3)`` and eigvec ``(N, 3, 3)`` of Sigma (columns).
    Returns ``(..., N)``. Float64 bisection (40 halvings: below 1e-12 m) on the secular equation of the closest-point problem.
    """
    p = p.double()
    e = (k * eigval.double().clamp_min(0).sqrt()).clamp_min(1e-12)  # semi-axes (N, 3)
    y = ((p.unsqueeze(-2) - mean.double()).unsqueeze(-2) @ eigvec.double()).squeeze(-2)  # (..., N, 3)
    inside = ((y / e) ** 2).sum(-1) <= 1.0
    lo = torch.zeros_like(y[..., 0])
    hi = (e.amax(-1) * y.norm(dim=-1)).clamp_min(1e-12)
    for _ in range(iters):  # fixed iteration count, vectorised over all points and ellipsoids
        mid = 0.5 * (lo + hi)
        f = ((e * y / (e**2 + mid.unsqueeze(-1))) ** 2).sum(-1)
        lo = torch.where(f > 1.0, mid, lo)
        hi = torch.where(f > 1.0, hi, mid)
    tau = 0.5 * (lo + hi)
    x = e**2 * y / (e**2 + tau.unsqueeze(-1))
    dist = (y - x).norm(dim=-1)
    return torch.where(inside, torch.zeros_like(dist), dist)


def _random_rotations(n: int, gen: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    det = torch.linalg.det(q)
    q[:, :, 0] = q[:, :, 0] * det.unsqueeze(-1)
    return q


class PointRobotGaussianEnv(EnvBase):
    """Toy TorchRL env: a ball robot, ``Categorical(8)`` primitives, a fixed Gaussian map in the observation.

    Args:
        num_rigid, num_flexible, num_background: Gaussians of each class (background ones are clutter the shield
            must ignore, placed in a larger box); ``num_padding`` extra invalid slots pad the map like the
            project's fixed-capacity map.
        box: the robot is clamped to ``[-box, box]^3``; obstacles are drawn in the same box, farther than
            ``clearance`` from the origin (the start).
        sigma_range: principal standard deviations of the obstacles (m).
        robot_radius, k: the ball radius and the envelope's sigma multiple used for ground-truth contact.
        yaw_per_step_deg: every +z/-z move also turns the end-effector about z by this much (a wrist that
            twists as it lifts, to exercise the shield's orientation cache criterion independently of the others).
        start_jitter: the start is uniform in ``[-start_jitter, start_jitter]^3`` (seeded by ``set_seed``).
        map_seed: seeds the map.
        batch_size: leading batch dims (all envs share the map).
        rigid_centers: optional ``(n, 3)`` means that replace the first rigid Gaussians (hand-placed obstacles).
        exclude: optional ``(M, 3) -> (M,) bool``; rigid and flexible means where it is True are redrawn.
    """

    def __init__(
        self,
        *,
        num_rigid: int = 24,
        num_flexible: int = 24,
        num_background: int = 0,
        num_padding: int = 8,
        box: float = 0.15,
        clearance: float = 0.09,
        sigma_range: tuple[float, float] = (0.006, 0.015),
        robot_radius: float = 0.02,
        k: float = 2.0,
        step: float = 0.01,
        yaw_per_step_deg: float = 0.0,
        start_jitter: float = 0.01,
        map_seed: int = 0,
        batch_size: Sequence[int] | torch.Size = (),
        rigid_centers: torch.Tensor | None = None,
        exclude: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> None:
        super().__init__(batch_size=torch.Size(batch_size), device="cpu")
        self.box, self.robot_radius, self.k, self.step_size = box, robot_radius, k, step
        self.yaw_step = math.radians(yaw_per_step_deg)
        self.start_jitter = start_jitter
        gen = torch.Generator().manual_seed(map_seed)

        def sample_means(n: int, half: float) -> torch.Tensor:
            out = torch.empty(0, 3, dtype=torch.float64)
            while out.shape[0] < n:  # rejection in blocks, not per Gaussian
                cand = (torch.rand(4 * n + 8, 3, generator=gen, dtype=torch.float64) * 2 - 1) * half
                keep = cand.norm(dim=-1) >= clearance
                if exclude is not None:
                    keep = keep & ~exclude(cand)
                out = torch.cat([out, cand[keep]])
            return out[:n]

        n_obs = num_rigid + num_flexible
        means = [sample_means(n_obs, box), (torch.rand(num_background, 3, generator=gen, dtype=torch.float64) * 2 - 1) * 2 * box]
        if rigid_centers is not None:  # hand-placed rigid obstacles (tests)
            rc = torch.as_tensor(rigid_centers, dtype=torch.float64).reshape(-1, 3)
            means[0][: rc.shape[0]] = rc
        mean = torch.cat(means)
        n = mean.shape[0]
        sig = sigma_range[0] + (sigma_range[1] - sigma_range[0]) * torch.rand(n, 3, generator=gen, dtype=torch.float64)
        rot = _random_rotations(n, gen)
        cov = rot @ torch.diag_embed(sig**2) @ rot.transpose(-1, -2)
        labels = torch.cat(
            [
                torch.full((num_rigid,), RIGID),
                torch.full((num_flexible,), FLEXIBLE),
                torch.full((num_background,), BACKGROUND),
            ]
        )
        sem = torch.full((n, NUM_CLASSES), 0.05, dtype=torch.float64)
        sem[torch.arange(n), labels] = 1.0 - 0.05 * (NUM_CLASSES - 1)
        pad = num_padding
        eye = torch.eye(3, dtype=torch.float64).expand(pad, 3, 3) * 1e-4
        self.map = {
            "mean": torch.cat([mean, torch.zeros(pad, 3, dtype=torch.float64)]).float(),
            "cov": torch.cat([cov, eye]).float(),
            "sem": torch.cat([sem, torch.zeros(pad, NUM_CLASSES, dtype=torch.float64)]).float(),
            "opacity": torch.cat([torch.ones(n), torch.zeros(pad)]).float(),
            "valid": torch.cat([torch.ones(n, dtype=torch.bool), torch.zeros(pad, dtype=torch.bool)]),
        }
        self.labels = torch.cat([labels, torch.full((pad,), -1)])
        obstacle = labels != BACKGROUND  # ground truth only needs the rigid and flexible ones
        ev, evec = torch.linalg.eigh(cov[obstacle])
        self._eig = (mean[obstacle], ev, evec, labels[obstacle])
        self.capacity = n + pad

        bs = self.batch_size
        N = self.capacity
        self.observation_spec = Composite(
            robot=Composite(
                ee_pos=Unbounded((*bs, 3)),
                ee_quat=Unbounded((*bs, 4)),
                gripper=Bounded(0.0, 1.0, (*bs, 1)),
                shape=bs,
            ),
            task=Composite(phase=Bounded(0, 1, (*bs, 1), dtype=torch.int64), shape=bs),
            gaussians=Composite(
                mean=Unbounded((*bs, N, 3)),
                cov=Unbounded((*bs, N, 3, 3)),
                sem=Bounded(0.0, 1.0, (*bs, N, NUM_CLASSES)),
                opacity=Bounded(0.0, 1.0, (*bs, N)),
                valid=Binary(N, shape=(*bs, N), dtype=torch.bool),
                shape=bs,
            ),
            info=Composite(
                rigid_contact=Binary(1, shape=(*bs, 1), dtype=torch.bool),
                flexible_contact=Binary(1, shape=(*bs, 1), dtype=torch.bool),
                min_rigid_distance=Unbounded((*bs, 1)),
                shape=bs,
            ),
            shape=bs,
        )
        self.action_spec = Categorical(8, shape=bs)
        self.reward_spec = Unbounded((*bs, 1))
        self.goal = torch.tensor([0.8 * box, 0.0, 0.0])
        self._pos = torch.zeros(*bs, 3)
        self._grip = torch.zeros(*bs, 1)
        self._yaw = torch.zeros(*bs, 1)
        self._rng = torch.Generator().manual_seed(0)

    # -- helpers -------------------------------------------------------------------------------------------------
    def contact_distance(self, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(distance to the nearest rigid k-sigma ellipsoid, distance to the nearest flexible one), each (..., 1)."""
        mean, ev, evec, labels = self._eig
        d = ball_ellipsoid_distance(pos, mean, ev, evec, self.k)
        inf = torch.tensor(float("inf"), dtype=d.dtype)
        rig = torch.where(labels == RIGID, d, inf).amin(-1, keepdim=True) if len(labels) else inf.expand(*pos.shape[:-1], 1)
        flex = torch.where(labels == FLEXIBLE, d, inf).amin(-1, keepdim=True) if len(labels) else inf.expand(*pos.shape[:-1], 1)
        return rig.float(), flex.float()

    def _obs(self) -> TensorDict:
        bs = self.batch_size
        rig, flex = self.contact_distance(self._pos)
        half = 0.5 * self._yaw
        quat = torch.cat([half.cos(), torch.zeros(*bs, 2), half.sin()], -1)
        gauss = {k: v.expand(*bs, *v.shape).clone() for k, v in self.map.items()}
        return TensorDict(
            {
                "robot": {"ee_pos": self._pos.clone(), "ee_quat": quat, "gripper": self._grip.clone()},
                "task": {"phase": (self._grip >= 0.5).long()},
                "gaussians": gauss,
                "info": {
                    "rigid_contact": rig <= self.robot_radius,
                    "flexible_contact": flex <= self.robot_radius,
                    "min_rigid_distance": rig.clamp_max(1e6),
                },
            },
            batch_size=bs,
        )

    # -- EnvBase ---------------------------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        bs = self.batch_size
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        mask = torch.ones(*bs, 1, dtype=torch.bool) if reset is None else reset.reshape(*bs, 1)
        j = self.start_jitter
        start = (torch.rand(*bs, 3, generator=self._rng) * 2 - 1) * j
        self._pos = torch.where(mask, start, self._pos)
        self._grip = torch.where(mask, torch.zeros_like(self._grip), self._grip)
        self._yaw = torch.where(mask, torch.zeros_like(self._yaw), self._yaw)
        return self._obs()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        a = tensordict.get("action").long()
        if a.shape != self.batch_size or bool(((a < 0) | (a > 7)).any()):
            raise ValueError(f"action must be an index in 0..7 with shape {tuple(self.batch_size)}, got {a}")
        self._pos = (self._pos + MOVES[a] * self.step_size).clamp(-self.box, self.box)
        g = self._grip
        self._grip = torch.where((a == OPEN).unsqueeze(-1), 0.0, torch.where((a == CLOSE).unsqueeze(-1), 1.0, g))
        self._yaw = self._yaw + self.yaw_step * ((a == 4) | (a == 5)).unsqueeze(-1).float()
        out = self._obs()
        out.set("reward", -(self._pos - self.goal).norm(dim=-1, keepdim=True))
        out.set("done", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        out.set("terminated", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._rng = torch.Generator().manual_seed(0 if seed is None else int(seed))


class PointRobotPredictor:
    """Look-ahead of the 8 primitives for the point robot: ``(..., 8, H, 4)`` configurations ``(x, y, z, gripper)``.

    Step ``h`` (1..H) of a move primitive sits at ``pos + h * step * direction``; gripper primitives keep the
    position and set the gripper to 0 (open) or 1 (close).
    """

    def __init__(
        self,
        pos_key=("robot", "ee_pos"),
        gripper_key=("robot", "gripper"),
        step: float = 0.01,
        horizon: int = 3,
    ) -> None:
        self.pos_key, self.gripper_key, self.step, self.horizon = pos_key, gripper_key, step, horizon
        self.moves = MOVES

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        pos = td.get(self.pos_key)
        grip = td.get(self.gripper_key)
        h = torch.arange(1, self.horizon + 1, dtype=pos.dtype, device=pos.device)
        xyz = pos[..., None, None, :] + self.step * h[:, None] * self.moves.to(pos)[:, None, :]  # (..., 8, H, 3)
        g = grip[..., None, :].expand(*grip.shape[:-1], 8, 1).clone()
        g[..., OPEN, :] = 0.0
        g[..., CLOSE, :] = 1.0
        g = g.unsqueeze(-2).expand(*g.shape[:-1], self.horizon, 1)
        return torch.cat([xyz, g], -1)


class PointRobotCapsules:
    """The point robot as one zero-length capsule: ``(a, b (..., 1, 3), radius (1,))``."""

    def __init__(self, radius: float = 0.02) -> None:
        self.radius = torch.tensor([radius])

    def __call__(self, configs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        a = configs[..., None, :3]
        return a, a, self.radius.to(configs)
