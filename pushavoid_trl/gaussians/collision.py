"""Capsule versus Gaussian k-sigma envelope: batched, closed-form geometry for the action shield.

A Gaussian ``N(mu, Sigma)`` is treated as the solid ellipsoid ``E_k = {x : (x-mu)^T Sigma^-1 (x-mu) <= k^2}``
(its k-sigma envelope, k = 2 by default). A capsule is a segment ``[a, b]`` swept by a ball of radius ``r``.
The capsule touches the envelope exactly when the segment meets the Minkowski sum ``E_k (+) B(r)``.

That sum is not an ellipsoid, so the test replaces it by an ellipsoid of the same centre and computes the
segment-to-ellipsoid test *exactly* for that ellipsoid: the minimum over the segment of the quadratic form

    q(t) = (p(t) - mu)^T S^-1 (p(t) - mu),    p(t) = a + t (b - a),  t in [0, 1],

is a 1-D convex quadratic in ``t`` whose minimiser is ``t* = clamp(-u^T S^-1 d / u^T S^-1 u, 0, 1)`` with
``d = a - mu`` and ``u = b - a``. The capsule is said to hit the Gaussian when ``sqrt(q(t*)) < k``.
Two choices of ``S`` are offered (``inflation=``):

``"additive"`` (default, the issue's formula): ``S = Sigma + r^2 I``.
    Its support function is ``k sqrt(s + r^2)`` against the true ``k sqrt(s) + r``, with ``s = u^T Sigma u``
    for a unit direction ``u``. Comparing the two: the inflated ellipsoid **contains** the true
    ``E_k (+) B(r)`` (the test is conservative, it never misses a contact) **iff**
    ``sigma_max <= (k^2 - 1) / (2k) * r`` (0.75 r at k = 2), where ``sigma_max`` is the largest principal
    standard deviation. For a longer Gaussian it falls short along its long axis, by at most
    ``k sigma_max + r - k sqrt(sigma_max^2 + r^2) < r``. For small Gaussians it is generous: a point-like
    Gaussian (sigma -> 0) is kept at ``k r`` rather than ``r``.
``"outer"``: ``S = (1 + 1/p) Sigma + (1 + p) (r/k)^2 I`` with the trace-minimising ``p = sqrt(k^2 tr Sigma / 3 r^2)``.
    The classical outer bound of the sum of two ellipsoids: it always contains ``E_k (+) B(r)``, for any shape,
    so the test is conservative without any condition, and tighter than ``"additive"`` for small Gaussians.

Why containment matters twice: if the test at radius ``r + m`` contains ``E_k (+) B(r + m)``, then a pose found
clear at radius ``r + m`` is truly clear at radius ``r`` for every pose within ``m`` of it. The shield's cache uses
this (``ActionShield(cache_margin=m)``) so a mask reused after the end-effector moved by up to ``m`` stays safe.

Everything is one tensor expression over leading batch dims x segments x Gaussians: no Python loop over Gaussians.
"""

from __future__ import annotations

import math
from typing import Literal

import torch

__all__ = [
    "inflated_precision",
    "segment_min_quadratic",
    "capsule_gaussian_margin",
    "select_local_gaussians",
    "select_near_capsules",
    "envelope_reach",
    "gaussian_bounding_radii",
]

Inflation = Literal["additive", "outer"]


def _check_last(name: str, x: torch.Tensor, shape: tuple[int, ...]) -> None:
    if x.ndim < len(shape) or tuple(x.shape[x.ndim - len(shape):]) != shape:
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, shape))}), got {tuple(x.shape)}")


def _inv3(m: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of a batch of 3x3 matrices (adjugate / determinant).

    Why: ``torch.linalg.inv`` pays a LAPACK call overhead that dominates for the few thousand 3x3 systems the
    shield solves per step; the adjugate is a handful of fused element-wise ops.
    """
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    c00 = e * i - f * h
    c01 = -(d * i - f * g)
    c02 = d * h - e * g
    c10 = -(b * i - c * h)
    c11 = a * i - c * g
    c12 = -(a * h - b * g)
    c20 = b * f - c * e
    c21 = -(a * f - c * d)
    c22 = a * e - b * d
    det = a * c00 + b * c01 + c * c02
    adj = torch.stack(
        [torch.stack([c00, c10, c20], -1), torch.stack([c01, c11, c21], -1), torch.stack([c02, c12, c22], -1)],
        -2,
    )
    return adj / det[..., None, None]


def _slots(n_found: torch.Tensor, max_count: int, n: int, adaptive: bool) -> int:
    """Number of slots to gather: ``min(max_count, N)``, or with ``adaptive`` the next power of two (>= 8) above
    the largest qualifying count of the batch, capped the same way. A handful of distinct shapes, bounded cost,
    and no more work than the neighbourhood needs (one host sync for the size)."""
    cap = min(int(max_count), n)
    if not adaptive or cap == 0:
        return cap
    most = int(n_found.max()) if n_found.numel() else 0
    return min(cap, max(8, 1 << max(most - 1, 0).bit_length()))


def inflated_precision(
    cov: torch.Tensor,
    radius: torch.Tensor | float,
    k: float = 2.0,
    inflation: Inflation = "additive",
    eps: float = 1e-12,
) -> torch.Tensor:
    """Inverse of the covariance inflated by a capsule radius, for every (radius, Gaussian) pair.

    Args:
        cov: ``(..., G, 3, 3)`` Gaussian covariances (symmetric positive semi-definite).
        radius: ``(R,)`` capsule radii (or a float, then ``R`` is dropped).
        k: the envelope's sigma multiple (used by ``"outer"`` only).
        inflation: ``"additive"`` or ``"outer"``, see the module docstring.
        eps: isotropic floor added to the inflated matrix, so a degenerate (flat) Gaussian hit by a zero-radius
            capsule stays invertible.

    Returns:
        ``(..., R, G, 3, 3)`` precision matrices (``(..., G, 3, 3)`` for a float radius).
    """
    _check_last("cov", cov, (3, 3))
    scalar = not torch.is_tensor(radius)
    r = torch.as_tensor(radius, dtype=cov.dtype, device=cov.device).reshape(-1)
    if (r < 0).any():
        raise ValueError(f"capsule radius must be >= 0, got {r.tolist()}")
    eye = torch.eye(3, dtype=cov.dtype, device=cov.device)
    sig = cov.unsqueeze(-4)  # (..., 1, G, 3, 3)
    rr = r.view(-1, 1, 1, 1)  # (R, 1, 1, 1)
    if inflation == "additive":
        s = sig + (rr**2 + eps) * eye
    elif inflation == "outer":
        tr = torch.diagonal(cov, dim1=-2, dim2=-1).sum(-1).clamp_min(eps).unsqueeze(-2)[..., None, None]
        rk = rr / k
        # (1 + 1/p) Sigma + (1 + p) (r/k)^2 I with p = sqrt(tr Sigma / 3) / (r/k), written without 1/r.
        s = sig + (rk**2 + eps) * eye + rk * (math.sqrt(3.0) / tr.sqrt() * sig + (tr.sqrt() / math.sqrt(3.0)) * eye)
    else:
        raise ValueError(f"inflation must be 'additive' or 'outer', got {inflation!r}")
    prec = _inv3(s)
    return prec.squeeze(-4) if scalar else prec


def segment_min_quadratic(
    a: torch.Tensor,
    b: torch.Tensor,
    mean: torch.Tensor,
    precision: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact minimum over each segment of each Gaussian's quadratic form, with its minimiser.

    Args:
        a, b: ``(..., S, 3)`` segment endpoints.
        mean: ``(..., G, 3)`` Gaussian means.
        precision: ``(..., S, G, 3, 3)`` the (inflated) inverse covariance for every segment/Gaussian pair.
        All leading dims broadcast together.

    Returns:
        ``(q_min, t_star)``, each ``(..., S, G)``: the squared Mahalanobis distance from the segment to the mean,
        and the segment parameter in [0, 1] where it is reached.
    """
    _check_last("a", a, (3,))
    _check_last("b", b, (3,))
    _check_last("mean", mean, (3,))
    _check_last("precision", precision, (3, 3))
    d = a.unsqueeze(-2) - mean.unsqueeze(-3)  # (..., S, G, 3)
    u = (b - a).unsqueeze(-2)  # (..., S, 1, 3)
    pd = torch.einsum("...ij,...j->...i", precision, d)  # (..., S, G, 3); einsum beats batched 3x3 matmul
    dpd = (d * pd).sum(-1)
    upd = (u * pd).sum(-1)
    upu = torch.einsum("...i,...ij,...j->...", u, precision, u)
    degenerate = upu <= 1e-20
    t = torch.where(degenerate, torch.zeros_like(upd), -upd / upu.clamp_min(1e-20)).clamp(0.0, 1.0)
    q = (dpd + 2.0 * t * upd + t * t * upu).clamp_min(0.0)
    return q, t


def capsule_gaussian_margin(
    a: torch.Tensor,
    b: torch.Tensor,
    radius: torch.Tensor | float,
    mean: torch.Tensor,
    cov: torch.Tensor,
    k: float = 2.0,
    valid: torch.Tensor | None = None,
    inflation: Inflation = "additive",
) -> torch.Tensor:
    """Mahalanobis margin ``sqrt(min_t q(t)) - k`` of every capsule against every Gaussian.

    Positive means clear of the k-sigma envelope, negative means the capsule enters it. Callers reduce with
    ``amin`` over capsules/Gaussians and take the largest margin for the least-risk choice.

    Args:
        a, b: ``(..., C, 3)`` capsule segment endpoints.
        radius: ``(C,)`` capsule radii, or one float for all.
        mean: ``(..., G, 3)``; cov: ``(..., G, 3, 3)``; broadcast against ``a``'s leading dims.
        valid: optional ``(..., G)`` bool; invalid Gaussians get a margin of ``+inf``.

    Returns:
        ``(..., C, G)`` margins.
    """
    _check_last("a", a, (3,))
    if a.shape != b.shape:
        raise ValueError(f"capsule endpoints a {tuple(a.shape)} and b {tuple(b.shape)} must have the same shape")
    r = torch.as_tensor(radius, dtype=cov.dtype, device=cov.device).reshape(-1)
    if r.numel() == 1:
        r = r.expand(a.shape[-2])
    if r.numel() != a.shape[-2]:
        raise ValueError(f"radius has {r.numel()} entries for {a.shape[-2]} capsules")
    prec = inflated_precision(cov, r, k=k, inflation=inflation)  # (..., C, G, 3, 3)
    q, _ = segment_min_quadratic(a, b, mean, prec)
    margin = q.sqrt() - k
    if valid is not None:
        margin = margin.masked_fill(~valid.unsqueeze(-2), float("inf"))
    return margin


def _gather_smallest(key: torch.Tensor, ok: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor,
                     opacity: torch.Tensor | None, min_opacity: float, max_count: int, n: int, adaptive: bool):
    """The fixed-size slots both selectors share: the qualifying Gaussians (``ok``, opacity-filtered) with the
    smallest ``key``, gathered into (mean, cov, mask) of ``_slots`` width, plus the count that qualified."""
    if opacity is not None:
        ok = ok & (opacity >= min_opacity)
    n_found = ok.sum(-1)
    kk = _slots(n_found, max_count, n, adaptive)
    _, idx = torch.topk(key.masked_fill(~ok, float("inf")), kk, dim=-1, largest=False, sorted=False)
    mean_k = mean.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, 3))
    cov_k = cov.gather(-3, idx[..., None, None].expand(*idx.shape, 3, 3))
    return mean_k, cov_k, ok.gather(-1, idx), n_found


def select_local_gaussians(
    mean: torch.Tensor,
    cov: torch.Tensor,
    sem: torch.Tensor,
    valid: torch.Tensor,
    center: torch.Tensor,
    *,
    radius: float,
    max_count: int,
    class_index: int = 3,
    threshold: float = 0.5,
    opacity: torch.Tensor | None = None,
    min_opacity: float = 0.0,
    adaptive: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``max_count`` nearest Gaussians of one class around ``center``, as a fixed-size masked tensor.

    Why fixed-size: the map holds up to tens of thousands of padded slots; the shield must cost the same every
    step, so it gathers a constant ``K = min(max_count, N)`` candidates with ``topk`` and masks the ones that fail
    (invalid, class probability ``<= threshold``, opacity below ``min_opacity``, or farther than ``radius``).

    Args:
        mean ``(..., N, 3)``, cov ``(..., N, 3, 3)``, sem ``(..., N, C)`` soft class probabilities,
        valid ``(..., N)`` bool, center ``(..., 3)``, opacity ``(..., N)`` optional.

    Returns:
        ``(mean_k (..., K, 3), cov_k (..., K, 3, 3), mask_k (..., K) bool, n_found (...,) int64)`` where
        ``n_found`` counts every qualifying Gaussian before truncation to ``K`` (``n_found > K`` means the
        farthest qualifying ones were not tested: raise ``max_count``). With ``adaptive`` the number of slots
        ``K`` shrinks to the next power of two above the batch's largest ``n_found`` (never dropping one).
    """
    _check_last("gaussians mean", mean, (3,))
    _check_last("gaussians cov", cov, (3, 3))
    _check_last("center", center, (3,))
    n = mean.shape[-2]
    if sem.shape[-2] != n or valid.shape[-1] != n or cov.shape[-3] != n:
        raise ValueError(
            f"gaussians fields disagree on N: mean {tuple(mean.shape)}, cov {tuple(cov.shape)}, "
            f"sem {tuple(sem.shape)}, valid {tuple(valid.shape)}"
        )
    if not 0 <= class_index < sem.shape[-1]:
        raise ValueError(f"class_index {class_index} out of range for sem with {sem.shape[-1]} classes")
    if valid.dtype != torch.bool:
        raise TypeError(f"gaussians valid must be bool, got {valid.dtype}")
    d2 = (mean - center.unsqueeze(-2)).pow(2).sum(-1)  # (..., N)
    ok = valid & (sem[..., class_index] > threshold) & (d2 <= radius * radius)
    return _gather_smallest(d2, ok, mean, cov, opacity, min_opacity, max_count, n, adaptive)


def gaussian_bounding_radii(cov: torch.Tensor, k_sigma: float) -> torch.Tensor:
    """k * sqrt(largest eigenvalue): the radius of a sphere that holds the k-sigma ellipsoid."""
    return k_sigma * torch.linalg.eigvalsh(cov)[..., -1].clamp_min(0.0).sqrt()


def envelope_reach(
    cov: torch.Tensor, radius: torch.Tensor, k: float = 2.0, inflation: Inflation = "additive", eps: float = 1e-12
) -> torch.Tensor:
    """Upper bound ``k sqrt(tr S)`` on how far from its mean the inflated test can flag a point (``(..., R, G)``).

    Every flagged point satisfies ``(x-mu)^T S^-1 (x-mu) < k^2``, so ``|x - mu| < k sqrt(lambda_max(S)) <=
    k sqrt(tr S)``; the trace needs no inverse, so this bound is cheap for the whole map.
    """
    r = torch.as_tensor(radius, dtype=cov.dtype, device=cov.device).reshape(-1)
    tr = torch.diagonal(cov, dim1=-2, dim2=-1).sum(-1).clamp_min(0.0).unsqueeze(-2)  # (..., 1, G)
    rr = r.view(-1, 1)
    if inflation == "additive":
        trs = tr + 3.0 * (rr**2 + eps)
    elif inflation == "outer":
        rk = rr / k
        trc = tr.clamp_min(eps)
        trs = tr + 3.0 * (rk**2 + eps) + rk * (math.sqrt(3.0) * trc.sqrt() + math.sqrt(3.0) * trc.sqrt())
    else:
        raise ValueError(f"inflation must be 'additive' or 'outer', got {inflation!r}")
    return k * trs.sqrt()


def select_near_capsules(
    mean: torch.Tensor,
    cov: torch.Tensor,
    sem: torch.Tensor,
    valid: torch.Tensor,
    a: torch.Tensor,
    b: torch.Tensor,
    radius: torch.Tensor,
    spread: torch.Tensor,
    *,
    max_count: int,
    k: float = 2.0,
    inflation: Inflation = "additive",
    class_index: int = 3,
    threshold: float = 0.5,
    opacity: torch.Tensor | None = None,
    min_opacity: float = 0.0,
    adaptive: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Lossless prefilter: the ``max_count`` class Gaussians that the capsule test could possibly flag.

    Each capsule ``c`` is summarised by one bounding segment ``[a_c, b_c]`` and a ``spread_c`` such that every
    segment the shield will test for that capsule lies within ``spread_c`` of it (e.g. the mean segment over
    candidates and look-ahead steps, and the largest endpoint deviation from it). A Gaussian can only be
    flagged by capsule ``c`` when ``dist(mu, [a_c, b_c]) - spread_c <= envelope_reach`` (see
    :func:`envelope_reach`), so keeping the ``max_count`` smallest slacks loses nothing unless more than
    ``max_count`` qualify (``n_found`` says so). Unlike a fixed radius around the end-effector, this covers a
    long forearm capsule as well as the fingers, and needs no radius to tune.

    Args:
        mean ``(..., N, 3)``, cov ``(..., N, 3, 3)``, sem ``(..., N, C)``, valid ``(..., N)``;
        a, b ``(..., Cap, 3)`` bounding segments; radius ``(Cap,)`` capsule radii (any cache margin included);
        spread ``(..., Cap)``.

    Returns:
        as :func:`select_local_gaussians`.
    """
    _check_last("gaussians mean", mean, (3,))
    n = mean.shape[-2]
    if valid.dtype != torch.bool:
        raise TypeError(f"gaussians valid must be bool, got {valid.dtype}")
    lead = valid.shape[:-1]
    cap = a.shape[-2]
    cls = valid & (sem[..., class_index] > threshold)
    if opacity is not None:
        cls = cls & (opacity >= min_opacity)
    # The slack only matters for the class Gaussians (the rest are masked below), and a map holds a few
    # hundred of them in 16,384 slots: compute it on those alone, gathered flat over the batch.
    B = max(1, int(torch.Size(lead).numel()))
    bi, ni = cls.reshape(B, n).nonzero(as_tuple=True)
    a_f = a.expand(*lead, cap, 3).reshape(B, cap, 3).index_select(0, bi)  # (M, Cap, 3)
    u = b.expand(*lead, cap, 3).reshape(B, cap, 3).index_select(0, bi) - a_f
    w = mean.reshape(B, n, 3)[bi, ni].unsqueeze(-2) - a_f  # (M, Cap, 3)
    uu = (u * u).sum(-1).clamp_min(1e-20)  # (M, Cap)
    t = ((w * u).sum(-1) / uu).clamp(0.0, 1.0)
    dist = (w - t.unsqueeze(-1) * u).norm(dim=-1)
    reach = envelope_reach(cov.reshape(B, n, 3, 3)[bi, ni], radius, k=k, inflation=inflation).transpose(0, 1)
    sp = spread.expand(*lead, cap).reshape(B, cap).index_select(0, bi)
    slack = torch.full((B, n), float("inf"), dtype=mean.dtype, device=mean.device)
    slack[bi, ni] = (dist - sp - reach).amin(-1)
    slack = slack.reshape(*lead, n)
    ok = cls & (slack <= 0)  # the opacity filter is already in cls
    return _gather_smallest(slack, ok, mean, cov, None, min_opacity, max_count, n, adaptive)
