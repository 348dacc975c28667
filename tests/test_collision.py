"""Capsule vs Gaussian geometry (pushavoid_trl.gaussians.collision) against brute-force references."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pushavoid_trl.gaussians.collision import (
    capsule_gaussian_margin,
    inflated_precision,
    segment_min_quadratic,
    select_local_gaussians,
)
from pushavoid_trl.testing.toy_scene import ball_ellipsoid_distance

torch.set_default_dtype(torch.float32)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _random_cov(gen: torch.Generator, n: int, lo: float, hi: float) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(n, 3, 3, generator=gen, dtype=torch.float64))
    sig = lo + (hi - lo) * torch.rand(n, 3, generator=gen, dtype=torch.float64)
    return q @ torch.diag_embed(sig**2) @ q.transpose(-1, -2)


def _reference_inflated(cov: torch.Tensor, r: float, k: float, inflation: str) -> torch.Tensor:
    """The inflated covariance written out directly from the docstring's formulas."""
    eye = torch.eye(3, dtype=cov.dtype)
    if inflation == "additive":
        return cov + r * r * eye
    tr = torch.diagonal(cov, dim1=-2, dim2=-1).sum(-1)[..., None, None]
    p = (k * k * tr / (3 * r * r)).sqrt()
    return (1 + 1 / p) * cov + (1 + p) * (r / k) ** 2 * eye


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31 - 1),
    radius=st.floats(0.001, 0.05),
    seg_scale=st.floats(0.0, 0.2),
    inflation=st.sampled_from(["additive", "outer"]),
)
def test_segment_distance_matches_dense_sampling(seed, radius, seg_scale, inflation):
    """The closed-form clamped minimiser equals a dense sampling of t along the segment (float64)."""
    gen = torch.Generator().manual_seed(seed)
    k = 2.0
    G = 6
    cov = _random_cov(gen, G, 0.002, 0.04)
    mean = torch.randn(G, 3, generator=gen, dtype=torch.float64) * 0.1
    a = torch.randn(1, 3, generator=gen, dtype=torch.float64) * 0.1
    b = a + torch.randn(1, 3, generator=gen, dtype=torch.float64) * seg_scale

    margin = capsule_gaussian_margin(a, b, radius, mean, cov, k=k, inflation=inflation)  # (1, G)

    t = torch.linspace(0, 1, 20001, dtype=torch.float64)
    pts = a + t[:, None] * (b - a)  # (T, 3)
    prec = torch.linalg.inv(_reference_inflated(cov, radius, k, inflation))  # (G, 3, 3)
    d = pts[None] - mean[:, None]  # (G, T, 3)
    q = torch.einsum("gti,gij,gtj->gt", d, prec, d)
    ref = q.amin(-1).sqrt() - k
    # the exact minimum can only be below the sampled one, and the sampling gap is tiny
    assert torch.all(margin[0] <= ref + 1e-6)
    assert torch.allclose(margin[0], ref, atol=1e-4, rtol=1e-5)


def test_batched_candidates_capsules_gaussians_in_one_expression():
    """Leading batch x candidates x capsules x Gaussians broadcast to the same values as a per-element loop."""
    gen = torch.Generator().manual_seed(1)
    B, A, C, G = 2, 8, 3, 5
    cov = _random_cov(gen, B * G, 0.005, 0.03).reshape(B, 1, G, 3, 3)
    mean = (torch.randn(B, 1, G, 3, generator=gen, dtype=torch.float64) * 0.1)
    a = torch.randn(B, A, C, 3, generator=gen, dtype=torch.float64) * 0.1
    b = a + torch.randn(B, A, C, 3, generator=gen, dtype=torch.float64) * 0.05
    r = torch.tensor([0.01, 0.02, 0.03], dtype=torch.float64)
    out = capsule_gaussian_margin(a, b, r, mean, cov)
    assert out.shape == (B, A, C, G)
    for bi, ai, ci, gi in [(0, 0, 0, 0), (1, 7, 2, 4), (0, 3, 1, 2), (1, 5, 0, 3)]:
        one = capsule_gaussian_margin(
            a[bi, ai, ci][None], b[bi, ai, ci][None], r[ci : ci + 1], mean[bi, 0, gi][None], cov[bi, 0, gi][None]
        )
        assert torch.allclose(out[bi, ai, ci, gi], one[0, 0], atol=1e-9)
    # the minimiser is in [0, 1]
    prec = inflated_precision(cov, r)  # (B, 1, C, G, 3, 3): shared by the 8 candidates
    _, tstar = segment_min_quadratic(a, b, mean, prec)
    assert ((tstar >= 0) & (tstar <= 1)).all()


def _minkowski_samples(gen, mean, cov, k, r, n):
    """Points of the true capsule-ball (+) k-sigma ellipsoid: mu + k L z + r w, |z|, |w| <= 1, on the boundary."""
    L = torch.linalg.cholesky(cov)
    z = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    z = z / z.norm(dim=-1, keepdim=True)
    w = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    w = w / w.norm(dim=-1, keepdim=True)
    # support point in direction w of the ellipsoid, then push out by r along w: the sum's boundary
    Sw = (cov @ w.unsqueeze(-1)).squeeze(-1)
    support = k * Sw / (w * Sw).sum(-1, keepdim=True).sqrt()
    return torch.cat([mean + support + r * w, mean + (k * (L @ z.unsqueeze(-1)).squeeze(-1))])


def test_outer_inflation_always_contains_true_minkowski_sum():
    gen = torch.Generator().manual_seed(2)
    k = 2.0
    for sig_hi in (0.005, 0.05, 0.3):  # small, comparable and long Gaussians
        cov = _random_cov(gen, 1, 0.001, sig_hi)[0]
        r = 0.02
        x = _minkowski_samples(gen, torch.zeros(3, dtype=torch.float64), cov, k, r, 4000)
        prec = inflated_precision(cov[None], r, k=k, inflation="outer")[0]
        q = torch.einsum("ni,ij,nj->n", x, prec, x)
        assert q.max() <= k * k * (1 + 1e-6)


def test_additive_inflation_containment_condition_is_the_documented_one():
    """Sigma + r^2 I contains the true sum iff sigma_max <= (k^2 - 1) / (2k) r; beyond it the long tip leaks."""
    gen = torch.Generator().manual_seed(3)
    k, r = 2.0, 0.02
    bound = (k * k - 1) / (2 * k) * r
    ok_cov = torch.diag(torch.tensor([0.99 * bound, 0.5 * bound, 0.2 * bound], dtype=torch.float64) ** 2)
    x = _minkowski_samples(gen, torch.zeros(3, dtype=torch.float64), ok_cov, k, r, 4000)
    prec = inflated_precision(ok_cov[None], r, k=k)[0]
    assert torch.einsum("ni,ij,nj->n", x, prec, x).max() <= k * k * (1 + 1e-6)
    long_cov = torch.diag(torch.tensor([3 * r, 0.5 * bound, 0.5 * bound], dtype=torch.float64) ** 2)
    tip = torch.tensor([k * 3 * r + 0.99 * r, 0.0, 0.0], dtype=torch.float64)  # inside the true sum
    prec = inflated_precision(long_cov[None], r, k=k)[0]
    assert tip @ prec @ tip > k * k  # the additive test misses it, as documented


def test_local_selection_is_fixed_size_nearest_rigid_within_radius():
    gen = torch.Generator().manual_seed(4)
    N, K = 500, 32
    mean = torch.rand(N, 3, generator=gen) * 2 - 1
    cov = torch.eye(3).expand(N, 3, 3) * 1e-4
    sem = torch.softmax(torch.randn(N, 4, generator=gen) * 3, -1)
    valid = torch.rand(N, generator=gen) > 0.2
    center = torch.tensor([0.1, -0.2, 0.0])
    radius = 0.6
    m_k, c_k, ok_k, n_found = select_local_gaussians(
        mean, cov, sem, valid, center, radius=radius, max_count=K, threshold=0.5
    )
    assert m_k.shape == (K, 3) and c_k.shape == (K, 3, 3) and ok_k.shape == (K,)
    d = (mean - center).norm(dim=-1)
    qual = valid & (sem[:, 3] > 0.5) & (d <= radius)
    assert int(n_found) == int(qual.sum())
    expected = torch.sort(d[qual]).values[: min(K, int(qual.sum()))]
    got = torch.sort((m_k[ok_k] - center).norm(dim=-1)).values
    assert torch.allclose(got, expected)
    # batched: leading dims pass through, and fewer slots than K
    m_b, _, ok_b, n_b = select_local_gaussians(
        mean[:10].expand(2, 10, 3), cov[:10].expand(2, 10, 3, 3), sem[:10].expand(2, 10, 4),
        valid[:10].expand(2, 10), center.expand(2, 3), radius=radius, max_count=K,
    )
    assert m_b.shape == (2, 10, 3) and ok_b.shape == (2, 10) and n_b.shape == (2,)


def test_toy_ground_truth_distance_matches_sampled_ellipsoid_surface():
    gen = torch.Generator().manual_seed(5)
    cov = _random_cov(gen, 3, 0.005, 0.03)
    mean = torch.randn(3, 3, generator=gen, dtype=torch.float64) * 0.05
    ev, evec = torch.linalg.eigh(cov)
    p = torch.randn(7, 3, generator=gen, dtype=torch.float64) * 0.15
    d = ball_ellipsoid_distance(p, mean, ev, evec, k=2.0)
    z = torch.randn(200000, 3, generator=gen, dtype=torch.float64)
    z = z / z.norm(dim=-1, keepdim=True)
    for g in range(3):
        surf = mean[g] + 2.0 * (evec[g] @ (ev[g].sqrt()[:, None] * (evec[g].T @ z.T))).T
        ref = torch.cdist(p, surf).amin(-1)
        inside = torch.einsum("ni,ij,nj->n", p - mean[g], torch.linalg.inv(cov[g]), p - mean[g]) <= 4.0
        ref = torch.where(inside, torch.zeros_like(ref), ref)
        assert torch.allclose(d[:, g], ref, atol=5e-4), (d[:, g], ref)
    assert math.isfinite(float(d.max()))


def test_swept_selection_is_lossless_for_the_capsule_test():
    """Everything the capsule test would flag against the whole map is kept by select_near_capsules."""
    from pushavoid_trl.gaussians.collision import select_near_capsules

    for seed in range(20):
        gen = torch.Generator().manual_seed(100 + seed)
        N, A, H, C, k = 400, 8, 3, 3, 2.0
        inflation = "additive" if seed % 2 else "outer"
        mean = torch.rand(N, 3, generator=gen, dtype=torch.float64) - 0.5
        cov = _random_cov(gen, N, 0.002, 0.03)
        sem = torch.softmax(torch.randn(N, 4, generator=gen, dtype=torch.float64) * 3, -1)
        valid = torch.rand(N, generator=gen) > 0.1
        base_a = (torch.rand(C, 3, generator=gen, dtype=torch.float64) - 0.5) * 0.6
        base_b = base_a + torch.randn(C, 3, generator=gen, dtype=torch.float64) * 0.2  # long links too
        jitter = torch.randn(A, H, 1, 3, generator=gen, dtype=torch.float64) * 0.03
        a, b = base_a + jitter, base_b + jitter  # (A, H, C, 3): candidates x steps move the whole robot
        r = torch.tensor([0.01, 0.03, 0.06], dtype=torch.float64)
        rigid = valid & (sem[:, 3] > 0.5)
        full = capsule_gaussian_margin(a, b, r, mean, cov, k=k, valid=rigid, inflation=inflation)
        a_bar, b_bar = a.mean(dim=(0, 1)), b.mean(dim=(0, 1))
        spread = torch.maximum((a - a_bar).norm(dim=-1), (b - b_bar).norm(dim=-1)).amax(dim=(0, 1))
        m_k, c_k, ok_k, n_found = select_near_capsules(
            mean, cov, sem, valid, a_bar, b_bar, r, spread, max_count=N, k=k, inflation=inflation
        )
        sel = capsule_gaussian_margin(a, b, r, m_k, c_k, k=k, valid=ok_k, inflation=inflation)
        flagged_full = full.amin(-1) < 0
        assert flagged_full.any()  # the scene is not vacuous
        assert torch.equal(flagged_full, sel.amin(-1) < 0)
        hit = flagged_full
        assert torch.allclose(full.amin(-1)[hit], sel.amin(-1)[hit])
        assert int(n_found) < int(rigid.sum())  # and it did filter


def test_swept_selection_equals_the_slack_computed_over_every_slot():
    """select_near_capsules computes its slack on the class Gaussians only: the same selection, bit for bit, as
    the expression over all slots x capsules (batched maps, both inflations, with and without opacity)."""
    from pushavoid_trl.gaussians.collision import _gather_smallest, envelope_reach, select_near_capsules

    gen = torch.Generator().manual_seed(3)
    B, N, cap = 3, 500, 5
    selected = 0
    for trial in range(6):
        mean = torch.rand(B, N, 3, generator=gen)
        cov = _random_cov(gen, B * N, 0.002, 0.03).float().reshape(B, N, 3, 3)
        sem = torch.softmax(torch.randn(B, N, 4, generator=gen) * 3, -1)
        valid = torch.rand(B, N, generator=gen) < 0.3
        a = torch.rand(B, cap, 3, generator=gen)
        b = a + torch.randn(B, cap, 3, generator=gen) * 0.2
        r, spread = torch.rand(cap, generator=gen) * 0.05, torch.rand(B, cap, generator=gen) * 0.05
        opacity = torch.rand(B, N, generator=gen) if trial % 2 else None
        inflation = "outer" if trial % 3 else "additive"
        u = b - a  # the expression over every slot, as the prefilter was first written
        w = mean.unsqueeze(-3) - a.unsqueeze(-2)
        t = ((w * u.unsqueeze(-2)).sum(-1) / (u * u).sum(-1, keepdim=True).clamp_min(1e-20)).clamp(0.0, 1.0)
        dist = (w - t.unsqueeze(-1) * u.unsqueeze(-2)).norm(dim=-1)
        slack = (dist - spread.unsqueeze(-1) - envelope_reach(cov, r, inflation=inflation)).amin(-2)
        ok = valid & (sem[..., 3] > 0.2) & (slack <= 0)
        want = _gather_smallest(slack, ok, mean, cov, opacity, 0.4, 16, N, False)
        got = select_near_capsules(mean, cov, sem, valid, a, b, r, spread, max_count=16, inflation=inflation,
                                   threshold=0.2, opacity=opacity, min_opacity=0.4)
        for x, y in zip(want, got):
            assert torch.equal(x, y)
        selected += int(want[2].sum())
    assert selected > 0  # not vacuous


def test_adaptive_slots_keep_every_qualifying_gaussian():
    gen = torch.Generator().manual_seed(6)
    N = 300
    mean = torch.rand(N, 3, generator=gen) * 2 - 1
    cov = torch.eye(3).expand(N, 3, 3) * 1e-4
    sem = torch.softmax(torch.randn(N, 4, generator=gen) * 3, -1)
    valid = torch.ones(N, dtype=torch.bool)
    center = torch.zeros(3)
    full = select_local_gaussians(mean, cov, sem, valid, center, radius=0.5, max_count=256)
    small = select_local_gaussians(mean, cov, sem, valid, center, radius=0.5, max_count=256, adaptive=True)
    n = int(full[3])
    assert 8 <= small[0].shape[0] < full[0].shape[0] and small[0].shape[0] >= n
    assert int(small[2].sum()) == int(full[2].sum()) == n
