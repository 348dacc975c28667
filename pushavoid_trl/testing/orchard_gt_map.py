"""A ground-truth Gaussian map of the orchard read from the physics: a stand-in for the perceived map in tests.

Every rigid and flexible capsule geom of the tree is tiled along its axis by Gaussians whose k-sigma envelope is
the capsule's own cross-section (radial sigma = R / k, axial sigma = spacing / k, so neighbours overlap).
Written under the same keys and shapes as the project's GaussianMap (``gaussians/mean, cov, sem, opacity,
hits, valid``), with one-hot semantics from ``env.geom_classes``: the shield can be tested on the orchard with
perception noise off, before (or independently of) the perception stage.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from pushavoid_trl.conventions.classes import FLEXIBLE, NUM_CLASSES, RIGID

__all__ = ["GroundTruthGaussianMap"]


class GroundTruthGaussianMap(Transform):
    """Writes ``gaussians/*`` from the parent orchard env's current geom poses (capsule geoms of given classes).

    Args:
        capacity: fixed number of slots (padded with invalid ones).
        spacing: distance between Gaussian centres along a geom's axis (m).
        k: the envelope's sigma multiple the shield will use.
        classes: geom classes to map (default rigid and flexible).
        max_height: geoms below ``-max_height`` (the scenarios park unused ones at z = -20) are skipped.
    """

    def __init__(self, capacity: int = 1024, spacing: float = 0.03, k: float = 2.0,
                 classes: tuple[int, ...] = (RIGID, FLEXIBLE), max_height: float = 5.0) -> None:
        keys = [("gaussians", n) for n in ("mean", "cov", "sem", "opacity", "hits", "valid")]
        super().__init__(in_keys=[], out_keys=keys)
        self.capacity, self.spacing, self.k, self.classes, self.max_height = capacity, spacing, k, classes, max_height

    def _map(self) -> dict[str, torch.Tensor]:
        env = self.parent.base_env
        physics, gc = env.physics, env.geom_classes.numpy()
        model, data = physics.model, physics.data
        means, covs, sems = [], [], []
        for g in np.where(np.isin(gc, self.classes))[0]:  # a few dozen geoms, not Gaussians
            if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE:
                continue
            pos, rot = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3)
            if pos[2] < -self.max_height:
                continue
            radius, half = model.geom_size[g][:2]
            n = max(2, int(np.ceil(2 * (half + radius) / self.spacing)) + 1)
            t = np.linspace(-(half + radius * 0.5), half + radius * 0.5, n)
            means.append(pos + t[:, None] * rot[:, 2])
            local = np.diag([(radius / self.k) ** 2, (radius / self.k) ** 2, (self.spacing / self.k) ** 2])
            covs.append(np.broadcast_to(rot @ local @ rot.T, (n, 3, 3)))
            sem = np.full((n, NUM_CLASSES), 0.0)
            sem[:, gc[g]] = 1.0
            sems.append(sem)
        N = self.capacity
        mean = np.zeros((N, 3))
        cov = np.broadcast_to(np.eye(3) * 1e-6, (N, 3, 3)).copy()
        sem = np.zeros((N, NUM_CLASSES))
        valid = np.zeros(N, dtype=bool)
        if means:
            m, c, s = np.concatenate(means), np.concatenate(covs), np.concatenate(sems)
            if len(m) > N:
                raise ValueError(f"GroundTruthGaussianMap: {len(m)} Gaussians exceed capacity {N}")
            mean[: len(m)], cov[: len(m)], sem[: len(m)], valid[: len(m)] = m, c, s, True
        f = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
        hits = torch.as_tensor(valid.astype(np.int64) * 1000)  # ground truth: as if seen many times
        return {"mean": f(mean), "cov": f(cov), "sem": f(sem), "opacity": f(valid), "hits": hits,
                "valid": torch.as_tensor(valid)}

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        for name, val in self._map().items():
            next_tensordict.set(("gaussians", name), val)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        N, bs = self.capacity, observation_spec.shape
        if len(bs):
            raise ValueError(f"GroundTruthGaussianMap reads one physics: use it inside each env, got batch {bs}")
        observation_spec["gaussians", "mean"] = Unbounded((N, 3))
        observation_spec["gaussians", "cov"] = Unbounded((N, 3, 3))
        observation_spec["gaussians", "sem"] = Bounded(0.0, 1.0, (N, NUM_CLASSES))
        observation_spec["gaussians", "opacity"] = Bounded(0.0, 1.0, (N,))
        observation_spec["gaussians", "valid"] = Binary(N, shape=(N,), dtype=torch.bool)
        observation_spec["gaussians", "hits"] = Unbounded((N,), dtype=torch.int64)
        return observation_spec
