"""A ground-truth Gaussian map of the orchard read from the physics: a stand-in for the perceived map in tests.

The map itself is :func:`pushavoid_trl.gaussians.ground_truth.capsule_gaussians` (every rigid and flexible
capsule geom tiled by Gaussians whose k-sigma envelope is its cross-section), written under the project's
GaussianMap keys (``gaussians/mean, cov, sem, opacity, hits, valid``) on every step: the shield can be tested on
the orchard with perception noise off, before (or independently of) the perception stage.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from pushavoid_trl.conventions.classes import FLEXIBLE, NUM_CLASSES, RIGID
from pushavoid_trl.gaussians.ground_truth import capsule_gaussians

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
        return capsule_gaussians(env.physics, env.geom_classes.numpy(), capacity=self.capacity, spacing=self.spacing,
                                 k=self.k, classes=self.classes, max_height=self.max_height)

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
