"""Queries on the map used by the proprioceptive state (fruit centre, distance to a class), and the small-vector
helpers that the map update and the render share."""
from __future__ import annotations

import torch

from pushavoid_trl.conventions.classes import FRUIT


def argmax_class(sem: torch.Tensor) -> torch.Tensor:
    """``sem.argmax(-1)`` (first maximum wins) as a running comparison over the 4 channels:
    torch's reduction over a last dim of 4 is ~50x slower on CPU than these elementwise ops."""
    best = sem[..., 0]
    idx = torch.zeros(sem.shape[:-1], dtype=torch.int64, device=sem.device)
    for c in range(1, sem.shape[-1]):
        better = sem[..., c] > best
        best = torch.where(better, sem[..., c], best)
        idx = torch.where(better, torch.full_like(idx, c), idx)
    return idx


def vecmat3(x: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """Row vectors times matrices, ``x^T M`` for (P, 3) and (P, 3, 3) (so ``R^T x`` for a rotation R): the same
    bits as ``(x[:, :, None] * M).sum(1)``, whose strided reduction over the 3 rows is ~10x slower on CPU, with
    its three terms added in the order that sum adds them."""
    return (x[:, 0, None] * M[:, 0] + x[:, 1, None] * M[:, 1]) + x[:, 2, None] * M[:, 2]


def _norm3(x: torch.Tensor) -> torch.Tensor:
    """``x.norm(dim=-1)`` for (…, 3), elementwise (same reason as :func:`argmax_class`)."""
    return (x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1] + x[..., 2] * x[..., 2]).sqrt()


def class_weights(sem: torch.Tensor, opacity: torch.Tensor, valid: torch.Tensor, cls: int) -> torch.Tensor:
    """(…, N) weight ``opacity * P(cls)`` of the Gaussians whose argmax class is ``cls``, else 0."""
    is_cls = argmax_class(sem) == cls
    return torch.where(valid & is_cls, opacity * sem[..., cls], torch.zeros_like(opacity))


def estimate_fruit_center(
    mean: torch.Tensor,
    sem: torch.Tensor,
    opacity: torch.Tensor,
    valid: torch.Tensor,
    radius_range: tuple[float, float] = (0.015, 0.08),
    min_gaussians: int = 8,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Fruit centre (…, 3) and evidence flag (…,) bool from the fruit Gaussians (not privileged).

    The map only holds the fruit's visible surface, whose opacity/probability-weighted mean sits
    about 2r/3 in front of the centre (a 2-3 cm bias for an apple). So the centre is the weighted
    algebraic least-squares sphere fit ``|x|^2 = 2 c.x + k`` (one batched 4x4 solve per env), which
    is unbiased on a spherical cap. Where the fit is not trustworthy (fewer than ``min_gaussians``
    fruit Gaussians, or a radius outside ``radius_range``, e.g. two fruits in view), the weighted
    mean is returned instead: a documented rule, not a silent fallback. No fruit evidence: (0, 0, 0)
    and flag False.
    """
    w = class_weights(sem, opacity, valid, FRUIT)
    wsum = w.sum(-1)
    seen = wsum > 0
    # the weighted mean in float64 (positions ~1 m, their spread ~1 cm), the rest relative to it
    m = ((w[..., None].double() * mean.double()).sum(-2) / wsum.double().clamp_min(1e-12)[..., None])
    y = mean - m[..., None, :].to(mean.dtype)
    A = torch.cat([2.0 * y, torch.ones_like(y[..., :1])], dim=-1)  # (…, N, 4)
    b = (y * y).sum(-1)
    Aw = A * w[..., None]
    M = (Aw.transpose(-1, -2) @ A).double()  # sum_n w A A^T as one matmul
    rhs = (Aw.transpose(-1, -2) @ b[..., None])[..., 0].double()
    ridge = 1e-12 * torch.eye(4, dtype=M.dtype, device=M.device) * (1.0 + M.diagonal(dim1=-2, dim2=-1).sum(-1))[..., None, None]
    sol = torch.linalg.solve(M + ridge, rhs[..., None])[..., 0]
    c = sol[..., :3]
    r2 = sol[..., 3] + (c * c).sum(-1)
    r = r2.clamp_min(0).sqrt()
    n = (w > 0).sum(-1)
    ok = seen & (n >= min_gaussians) & torch.isfinite(sol).all(-1) & (r >= radius_range[0]) & (r <= radius_range[1])
    ok = ok & (c.norm(dim=-1) <= radius_range[1])
    centre = torch.where(ok[..., None], m + c, m)
    centre = torch.where(seen[..., None], centre, torch.zeros_like(centre))
    return centre.to(mean.dtype), seen


def min_distance_to_classes(
    point: torch.Tensor,
    mean: torch.Tensor,
    sem: torch.Tensor,
    opacity: torch.Tensor,
    valid: torch.Tensor,
    classes: tuple[int, ...],
    d_max: float,
) -> torch.Tensor:
    """(…, len(classes)): :func:`min_distance_to_class` for several classes, one distance pass."""
    live = valid & (opacity > 0)
    cls = argmax_class(sem)
    d = _norm3(mean - point[..., None, :])
    out = []
    for c in classes:  # a handful of classes, not Gaussians
        dc = torch.where(live & (cls == c), d, torch.full_like(d, float(d_max)))
        out.append(dc.amin(-1) if d.shape[-1] else torch.full(point.shape[:-1], float(d_max), dtype=point.dtype))
    return torch.stack(out, dim=-1).clamp_max(d_max)


def min_distance_to_class(
    point: torch.Tensor,
    mean: torch.Tensor,
    sem: torch.Tensor,
    opacity: torch.Tensor,
    valid: torch.Tensor,
    cls: int,
    d_max: float,
) -> torch.Tensor:
    """(…,) distance from ``point`` (…, 3) to the nearest Gaussian mean of class ``cls`` (argmax,
    opacity > 0), clipped to ``d_max``; ``d_max`` when the map holds none."""
    sel = (class_weights(sem, opacity, valid, cls) > 0)
    d = _norm3(mean - point[..., None, :])
    d = torch.where(sel, d, torch.full_like(d, float(d_max)))
    if d.shape[-1] == 0:
        return torch.full(point.shape[:-1], float(d_max), dtype=point.dtype, device=point.device)
    return d.amin(-1).clamp_max(d_max)
