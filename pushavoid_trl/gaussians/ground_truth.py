"""A ground-truth Gaussian map of the orchard read from the physics, under the perceived map's keys and shapes.

Every capsule geom of the chosen classes is tiled along its axis by Gaussians whose k-sigma envelope is the
capsule's own cross-section (radial sigma = R / k, axial sigma = spacing / k, so neighbours overlap), with one-hot
semantics and as many hits as a long-seen surface. Two users: the shield's tests, which check it with perception
out of the loop (``pushavoid_trl.testing.GroundTruthGaussianMap``), and the expert's lookahead, which forecasts
the pipeline shield's masks on its rehearsal copy (``pushavoid_trl.modules.shield_forecast``).
"""
from __future__ import annotations

import mujoco
import numpy as np
import torch

from pushavoid_trl.conventions.classes import FLEXIBLE, NUM_CLASSES, RIGID

GROUND_TRUTH_HITS = 1000  # as if seen many times: above any shield's min_hits


def _capsules(physics, gc: np.ndarray, classes: tuple[int, ...], max_height: float):
    """``(geom id, centre, rotation (3, 3), radius, half-length)`` of each capsule geom of ``classes`` in play (a few
    dozen geoms; the scenarios park unused ones below ``-max_height``)."""
    model, data = physics.model, physics.data
    for g in np.where(np.isin(gc, classes))[0]:
        pos = data.geom_xpos[g]
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE or pos[2] < -max_height:
            continue
        radius, half = model.geom_size[g][:2]
        yield g, pos, data.geom_xmat[g].reshape(3, 3), float(radius), float(half)


def capsule_gaussians(physics, geom_classes: np.ndarray, capacity: int = 1024, spacing: float = 0.03,
                      k: float = 2.0, classes: tuple[int, ...] = (RIGID, FLEXIBLE),
                      max_height: float = 5.0, pad: float = 0.0) -> dict[str, torch.Tensor]:
    """The map entries (``mean`` (N, 3), ``cov`` (N, 3, 3), ``sem`` (N, C), ``opacity``, ``hits``, ``valid`` (N,))
    of the capsule geoms of ``classes`` at their current poses, padded with invalid slots to ``capacity``.
    Geoms below ``-max_height`` (the scenarios park unused ones at z = -20) are skipped. ``pad`` (m) grows every
    envelope beyond its capsule, as a perceived map's Gaussians (a pixel's footprint wide) stand out of a surface."""
    gc = np.asarray(geom_classes)
    means, covs, sems = [], [], []
    for g, pos, rot, radius, half in _capsules(physics, gc, classes, max_height):
        radius = radius + pad
        n = max(2, int(np.ceil(2 * (half + radius) / spacing)) + 1)
        t = np.linspace(-(half + radius * 0.5), half + radius * 0.5, n)
        means.append(pos + t[:, None] * rot[:, 2])
        local = np.diag([(radius / k) ** 2, (radius / k) ** 2, (spacing / k) ** 2])
        covs.append(np.broadcast_to(rot @ local @ rot.T, (n, 3, 3)))
        sem = np.full((n, NUM_CLASSES), 0.0)
        sem[:, gc[g]] = 1.0
        sems.append(sem)
    mean = np.zeros((capacity, 3))
    cov = np.broadcast_to(np.eye(3) * 1e-6, (capacity, 3, 3)).copy()
    sem = np.zeros((capacity, NUM_CLASSES))
    valid = np.zeros(capacity, dtype=bool)
    if means:
        m, c, s = np.concatenate(means), np.concatenate(covs), np.concatenate(sems)
        if len(m) > capacity:
            raise ValueError(f"capsule_gaussians: {len(m)} Gaussians exceed capacity {capacity}")
        mean[: len(m)], cov[: len(m)], sem[: len(m)], valid[: len(m)] = m, c, s, True
    f = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
    return {"mean": f(mean), "cov": f(cov), "sem": f(sem), "opacity": f(valid),
            "hits": torch.as_tensor(valid.astype(np.int64) * GROUND_TRUTH_HITS), "valid": torch.as_tensor(valid)}


def capsule_segments(physics, geom_classes: np.ndarray, classes: tuple[int, ...] = (RIGID,),
                     max_height: float = 5.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The axis segments ``(start (M, 3), end (M, 3), radius (M,))`` of the capsule geoms that
    :func:`capsule_gaussians` maps for ``classes``, at their current poses."""
    starts, ends, radii = [], [], []
    for _, pos, rot, radius, half in _capsules(physics, np.asarray(geom_classes), classes, max_height):
        starts.append(pos - half * rot[:, 2]), ends.append(pos + half * rot[:, 2])
        radii.append(radius)
    return np.array(starts).reshape(-1, 3), np.array(ends).reshape(-1, 3), np.array(radii, dtype=float)
