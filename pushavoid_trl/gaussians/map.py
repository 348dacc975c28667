"""The semantic Gaussian map: a fixed-capacity, padded TensorDict updated online (Algorithm A1).

One update, all tensor ops over every env of the batch at once (no per-Gaussian Python loop):

1. ROI: pixels with a valid depth whose foreground probability ``1 - P_sem[bg]`` reaches
   ``roi_threshold`` (fruit, flexible and rigid classes).
2. Back-projection and the one-shot covariance (:func:`one_shot_covariance`): axial
   ``sigma_z = eta * d**2 + beta`` (Eq. 1) along the viewing ray, lateral ``lateral_scale * d / f``
   (pixel footprint) widened along the local depth gradient, rotated into the world frame.
3. Voxel-grid subsampling: the ROI pixels of one voxel merge into one candidate by moment matching
   (mean of the points; covariance = mean pixel covariance + scatter of the points; mean semantic
   vector). A voxel with one pixel keeps the exact one-shot covariance. If more than
   ``max_new_per_frame`` voxels remain, a seeded random subset of that size is kept.
4. Fusion by projective association: existing Gaussians are projected into the current view; a
   candidate matches the existing Gaussian in its own or a neighbouring pixel (3x3) whose depth
   re-projection error ``|z_existing - z_candidate|`` is below ``match_epsilon`` (nearest in 3D
   wins). Matched pairs fuse in information form (inverse-variance weighted mean and covariance);
   semantics fuse by a hits-weighted running mean (see :class:`GaussianMapConfig`).
5. Visibility pruning: an unmatched Gaussian that projects inside the image, in front of the
   observed surface by more than ``prune_sigmas * sigma_z + prune_margin`` (the depth seen at its
   pixel, or the minimum over a ``prune_window`` square), loses ``prune_decay`` opacity and is
   removed at zero: a pushed branch leaves no ghost. Silhouette edges are not eroded because a
   Gaussian that is still observed is matched by this frame's candidates and so is never pruned.
6. Unmatched candidates are appended into free slots; when the map is full the stalest, then
   least-seen, Gaussians are evicted and counted in ``dropped``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase

from pushavoid_trl.conventions.camera import BETA, ETA, pixel_rays, project_points
from pushavoid_trl.conventions.classes import NUM_CLASSES
from pushavoid_trl.gaussians.geometry import vecmat3

MAP_KEYS = ("mean", "cov", "sem", "opacity", "hits", "last_seen", "valid", "dropped", "frame")


@dataclass(frozen=True)
class GaussianMapConfig:
    """Parameters of the map update.

    Semantic fusion rule: hits-weighted running mean ``s <- (w s + sum s_new) / (w + n_new)`` with
    ``w = min(hits, sem_memory)``. A normalised product (naive Bayes) was rejected: the detector's
    errors are correlated from frame to frame (the same branch is confused again and again), so a
    product turns a persistent confusion into certainty, and one zero probability can never recover.
    The capped mean keeps the vector a calibrated average of recent evidence and lets a Gaussian
    whose class was wrong at first converge to the majority of its observations.
    """

    capacity: int = 16384
    max_new_per_frame: int = 1024
    voxel_size: float = 0.01  # m
    eta: float = ETA
    beta: float = BETA
    lateral_scale: float = 0.4  # lateral sigma = lateral_scale * pixel footprint d / f
    max_slope: float = 3.0  # clip of |grad d| / footprint, so depth edges do not make huge Gaussians
    min_depth: float = 0.02  # m, below: invalid (0 is "no return")
    max_depth: float = 4.0  # m, beyond: invalid
    roi_threshold: float = 0.5  # pixel is ROI when 1 - P(background) >= this
    match_epsilon: float = 0.02  # m, depth re-projection error for fusion
    sem_memory: float = 20.0  # cap of the semantic fusion weight
    opacity_init: float = 1.0
    opacity_gain: float = 0.25  # opacity regained when re-observed
    prune_decay: float = 0.35  # opacity lost per frame with free space observed behind
    prune_sigmas: float = 3.0
    prune_margin: float = 0.01  # m
    prune_window: int = 1  # px; 3 takes the nearest depth of the 3x3 around the Gaussian (more
    # conservative, but leaves ghosts next to any nearer occluder)

    def __post_init__(self) -> None:
        for name in ("capacity", "max_new_per_frame"):
            if getattr(self, name) < 1:
                raise ValueError(f"GaussianMapConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("voxel_size", "eta", "beta", "lateral_scale", "match_epsilon", "prune_decay"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GaussianMapConfig.{name} must be > 0, got {getattr(self, name)}")


def sigma_axial(depth: torch.Tensor, eta: float = ETA, beta: float = BETA) -> torch.Tensor:
    """Eq. (1): axial standard deviation sigma_z = eta * d^2 + beta (m)."""
    return eta * depth * depth + beta


def empty_map(batch_size: torch.Size | tuple[int, ...], capacity: int, device=None) -> TensorDict:
    """An empty map: every slot invalid, zero opacity, identity-scaled covariance, no NaN."""
    bs = torch.Size(batch_size)
    n = capacity
    cov = torch.eye(3, device=device).mul(1e-4).expand(*bs, n, 3, 3).clone()
    return TensorDict(
        {
            "mean": torch.zeros(*bs, n, 3, device=device),
            "cov": cov,
            "sem": torch.zeros(*bs, n, NUM_CLASSES, device=device),
            "opacity": torch.zeros(*bs, n, device=device),
            "hits": torch.zeros(*bs, n, dtype=torch.int64, device=device),
            "last_seen": torch.zeros(*bs, n, dtype=torch.int64, device=device),
            "valid": torch.zeros(*bs, n, dtype=torch.bool, device=device),
            "dropped": torch.zeros(*bs, 1, dtype=torch.int64, device=device),
            "frame": torch.zeros(*bs, 1, dtype=torch.int64, device=device),
        },
        batch_size=bs,
        device=device,
    )


def valid_depth_mask(depth: torch.Tensor, cfg: GaussianMapConfig) -> torch.Tensor:
    """Finite depth inside [min_depth, max_depth]; NaN, inf, 0 (no return) and negatives are invalid."""
    return torch.isfinite(depth) & (depth >= cfg.min_depth) & (depth <= cfg.max_depth)


def depth_gradient(depth: torch.Tensor, valid: torch.Tensor, max_step: torch.Tensor | None = None) -> torch.Tensor:
    """Central differences (..., H, W, 2) = (dd/du, dd/dv) in m per pixel.

    A neighbour only counts when its depth is valid and, if ``max_step`` (..., H, W) is given, within
    ``max_step`` of the centre: across a depth discontinuity (silhouette edge) the difference is
    not a surface slope. Such neighbours fall back to the centre value (one-sided difference).
    """
    d = torch.where(valid, depth, torch.zeros_like(depth))
    lead = d.shape[:-2]
    h, w = d.shape[-2:]
    d4 = d.reshape(-1, 1, h, w)
    v4 = valid.reshape(-1, 1, h, w)
    dp = F.pad(d4, (1, 1, 1, 1), mode="replicate")
    vp = F.pad(v4.to(d.dtype), (1, 1, 1, 1), mode="constant", value=0.0) > 0
    step = None if max_step is None else max_step.reshape(-1, 1, h, w)

    def nb(dy: int, dx: int) -> torch.Tensor:
        dn = dp[..., 1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
        ok = vp[..., 1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
        if step is not None:
            ok = ok & ((dn - d4).abs() <= step)
        return torch.where(ok, dn, d4)

    gu = 0.5 * (nb(0, 1) - nb(0, -1))
    gv = 0.5 * (nb(1, 0) - nb(-1, 0))
    g = torch.stack([gu, gv], dim=-1).reshape(*lead, h, w, 2)
    return g * valid[..., None]


def one_shot_covariance(
    depth: torch.Tensor,
    rays: torch.Tensor,
    grad: torch.Tensor,
    fx: torch.Tensor,
    fy: torch.Tensor,
    cfg: GaussianMapConfig,
    x_axis: torch.Tensor | None = None,
) -> torch.Tensor:
    """Covariance (P, 3, 3) of P pixels (Algorithm A1, OneShotCovariance).

    ``depth`` (P,) z-depth, ``rays`` (P, 3) unit-depth rays, ``grad`` (P, 2) depth gradient in m/px,
    ``fx``/``fy`` (P,) focal lengths. The result is in the frame of ``rays``: the optical frame by
    default, or any frame (the world) if ``x_axis`` (P, 3) gives the camera's x axis in it.
    Axial: sigma_z of Eq. (1) along the unit viewing ray, exactly (the lateral part lies in the
    plane orthogonal to the ray). Lateral: footprint s = lateral_scale * d / f per image axis,
    stretched along the depth gradient: Sigma_lat = S (I + g g^T) S with g = grad / (d / f) the
    surface slope (clipped to max_slope), i.e. a tilted patch covers sqrt(1 + |g|^2) times more
    surface along its slope.
    """
    r = rays / rays.norm(dim=-1, keepdim=True)
    if x_axis is None:
        x_axis = torch.zeros_like(r)
        x_axis[:, 0] = 1.0
    a1 = x_axis - (x_axis * r).sum(-1, keepdim=True) * r
    a1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    a2 = torch.linalg.cross(r, a1)
    foot_x = depth / fx
    foot_y = depth / fy
    g = torch.stack([grad[:, 0] / foot_x, grad[:, 1] / foot_y], dim=-1)
    gnorm = g.norm(dim=-1, keepdim=True)
    g = g * (cfg.max_slope / gnorm.clamp_min(cfg.max_slope))
    sx = cfg.lateral_scale * foot_x
    sy = cfg.lateral_scale * foot_y
    l00 = sx * sx * (1.0 + g[:, 0] * g[:, 0])
    l01 = sx * sy * g[:, 0] * g[:, 1]
    l11 = sy * sy * (1.0 + g[:, 1] * g[:, 1])
    sz = sigma_axial(depth, cfg.eta, cfg.beta)

    # A Sigma_lat A^T + sigma_z^2 r r^T, A = [a1 a2], written out (no tiny batched matmuls) on the flattened
    # (P, 9) layout: entry 3i+j of an outer product u v^T is u_i v_j, so the factors are u repeated per row
    # (``ui``) and per column (``uj``); the same products and sums as broadcasting (P, 3, 1) x (P, 1, 3), at
    # about half the cost (contiguous rows of 9 instead of strided 3x3 broadcasts)
    a1i, a1j = a1.repeat_interleave(3, 1), a1.repeat(1, 3)
    a2i, a2j = a2.repeat_interleave(3, 1), a2.repeat(1, 3)
    ri, rj = r.repeat_interleave(3, 1), r.repeat(1, 3)
    cov = (
        l00[:, None] * (a1i * a1j)
        + l01[:, None] * (a1i * a2j + a2i * a1j)
        + l11[:, None] * (a2i * a2j)
        + (sz * sz)[:, None] * (ri * rj)
    )
    return cov.view(cov.shape[0], 3, 3)


def _min_pool_valid_depth(depth: torch.Tensor, valid: torch.Tensor, window: int) -> torch.Tensor:
    """``window`` x ``window`` minimum over valid depths (B, H, W); +inf where the centre is invalid."""
    big = torch.full_like(depth, float("inf"))
    d = torch.where(valid, depth, big)
    if window <= 1:
        return d
    m = -F.max_pool2d(-d[:, None], kernel_size=window, stride=1, padding=window // 2)[:, 0]
    return torch.where(valid, m, big)


def _sorted_position(skey: torch.Tensor, count: torch.Tensor, q: torch.Tensor, q_cell: torch.Tensor) -> torch.Tensor:
    """``torch.searchsorted(skey, q)`` for keys sorted by cell, then depth (``count`` keys per cell), each query
    inside its own cell's key range.

    A query only ever lands among its own cell's keys (the cells' key ranges are disjoint and ordered), so its
    position is the cell's start plus the number of that cell's keys below it. Cells hold a handful of
    Gaussians, so a few gathers replace a binary search per query, whose cache misses cost ~80 ns each on
    tens of thousands of queries a frame. Falls back to the binary search when a cell holds many keys."""
    most = int(count.max()) if count.numel() else 0
    if most > 16:
        return torch.searchsorted(skey, q)
    start = torch.cumsum(count, 0) - count
    base, n_in = start[q_cell], count[q_cell]
    pos = base.clone()
    last = max(skey.numel() - 1, 0)
    for k in range(most):
        pos += (n_in > k) & (skey[(base + k).clamp_max(last)] < q)
    return pos


def _sym(c: torch.Tensor) -> torch.Tensor:
    return 0.5 * (c + c.transpose(-1, -2))


def inv3(a: torch.Tensor) -> torch.Tensor:
    """Inverse of (..., 3, 3) matrices by the adjugate (rows of the inverse are cross products of
    the columns). Hand-written because torch.linalg.inv dispatches one LAPACK call per tiny matrix
    on CPU, ~10x slower for thousands of 3x3 blocks."""
    c0, c1, c2 = a[..., :, 0], a[..., :, 1], a[..., :, 2]
    r0 = torch.linalg.cross(c1, c2)
    r1 = torch.linalg.cross(c2, c0)
    r2 = torch.linalg.cross(c0, c1)
    det = (c0 * r0).sum(-1)
    return torch.stack([r0, r1, r2], dim=-2) / det[..., None, None]


def min_eigenvalue_sym3(a: torch.Tensor) -> torch.Tensor:
    """Smallest eigenvalue of symmetric (..., 3, 3) matrices, closed form (trigonometric solution of
    the characteristic cubic); same reason as :func:`inv3` for not calling torch.linalg.eigvalsh."""
    p1 = a[..., 0, 1] ** 2 + a[..., 0, 2] ** 2 + a[..., 1, 2] ** 2
    q = (a[..., 0, 0] + a[..., 1, 1] + a[..., 2, 2]) / 3.0
    p2 = (a[..., 0, 0] - q) ** 2 + (a[..., 1, 1] - q) ** 2 + (a[..., 2, 2] - q) ** 2 + 2.0 * p1
    p = (p2 / 6.0).sqrt()
    eye = torch.eye(3, dtype=a.dtype, device=a.device)
    bm = (a - q[..., None, None] * eye) / p.clamp_min(1e-300)[..., None, None]
    det = (
        bm[..., 0, 0] * (bm[..., 1, 1] * bm[..., 2, 2] - bm[..., 1, 2] * bm[..., 2, 1])
        - bm[..., 0, 1] * (bm[..., 1, 0] * bm[..., 2, 2] - bm[..., 1, 2] * bm[..., 2, 0])
        + bm[..., 0, 2] * (bm[..., 1, 0] * bm[..., 2, 1] - bm[..., 1, 1] * bm[..., 2, 0])
    )
    r = (det / 2.0).clamp(-1.0, 1.0)
    phi = torch.acos(r) / 3.0
    lam_min = q + 2.0 * p * torch.cos(phi + 2.0 * torch.pi / 3.0)
    return torch.where(p > 0, lam_min, q)


@torch.no_grad()
def update_map(
    gmap: TensorDictBase,
    depth: torch.Tensor,
    sem_probs: torch.Tensor,
    pose: torch.Tensor,
    K: torch.Tensor,
    cfg: GaussianMapConfig,
    generator: torch.Generator | list[torch.Generator] | None = None,
) -> TensorDict:
    """One frame of Algorithm A1 (+ pruning and eviction) for every env of the batch.

    gmap: map TensorDict with batch dims ``L`` (see :func:`empty_map`); depth (*L, H, W);
    sem_probs (*L, H, W, 4); pose (*L, 4, 4) world<-camera (OpenCV); K (*L, 3, 3).
    Returns a new map TensorDict (the input is not modified). ``generator`` may be a list of one generator per
    env (flattened batch order): env b then subsamples exactly as a single-env update with ``generator[b]``.
    """
    lead = gmap.batch_size
    H, W = depth.shape[-2:]
    expect = {"depth": (*lead, H, W), "sem_probs": (*lead, H, W, NUM_CLASSES), "pose": (*lead, 4, 4), "K": (*lead, 3, 3)}
    for name, t in (("depth", depth), ("sem_probs", sem_probs), ("pose", pose), ("K", K)):
        if tuple(t.shape) != tuple(expect[name]):
            raise ValueError(f"update_map: {name} has shape {tuple(t.shape)}, expected {expect[name]}")
    B = max(1, int(torch.Size(lead).numel()))
    N = gmap["mean"].shape[-2]
    dev = depth.device
    f64 = torch.float64
    m = gmap.reshape(B).clone()
    depth = depth.reshape(B, H, W).to(f64)
    probs = sem_probs.reshape(B, H, W, NUM_CLASSES).to(f64)
    probs = torch.where(torch.isfinite(probs), probs, torch.zeros_like(probs))
    pose = pose.reshape(B, 4, 4).to(f64)
    K = K.reshape(B, 3, 3).to(f64)
    # contiguous copies: index_select on a strided view of the pose takes a path 15-20x slower (~0.2 ms a call
    # at B=8 on these CPUs), and it is called per pixel and per Gaussian below; same values
    R = pose[:, :3, :3].contiguous()
    t = pose[:, :3, 3].contiguous()
    frame = m["frame"][:, 0] + 1
    m["frame"] = frame[:, None]

    # ---- 1-2: ROI, back-projection, one-shot covariance --------------------------------------
    dvalid = valid_depth_mask(depth, cfg)
    dclean = torch.where(dvalid, depth, torch.zeros_like(depth))
    roi = dvalid & ((1.0 - probs[..., 0]) >= cfg.roi_threshold)
    # a step larger than max_slope pixel footprints is a depth edge, not a slope
    max_step = cfg.max_slope * dclean / torch.minimum(K[:, 0, 0], K[:, 1, 1])[:, None, None]
    grad = depth_gradient(dclean, dvalid, max_step)
    # rays rotated into the world once per env (one batched matmul over the image)
    rays_w = torch.bmm(pixel_rays(K, H, W).reshape(B, H * W, 3), R.transpose(-1, -2)).reshape(B * H * W, 3)
    pflat = roi.reshape(-1).nonzero(as_tuple=True)[0]  # flat (env, row, col) index of ROI pixels
    pb = torch.div(pflat, H * W, rounding_mode="floor")
    d_p = dclean.reshape(-1).index_select(0, pflat)
    ray_p = rays_w.index_select(0, pflat)
    Kp = K.index_select(0, pb)
    cov_w = one_shot_covariance(
        d_p, ray_p, grad.reshape(-1, 2).index_select(0, pflat), Kp[:, 0, 0], Kp[:, 1, 1], cfg,
        x_axis=R[:, :, 0].contiguous().index_select(0, pb),
    )
    pts_w = ray_p * d_p[:, None] + t.index_select(0, pb)
    sem_p = probs.reshape(-1, NUM_CLASSES).index_select(0, pflat)
    sem_p = sem_p / sem_p.sum(-1, keepdim=True).clamp_min(1e-12)
    foot_p = cfg.lateral_scale * d_p / torch.sqrt(Kp[:, 0, 0] * Kp[:, 1, 1])  # lateral sigma (m)

    # ---- 3: voxel-grid merge (moment matching), then at most K per env -----------------------
    if pb.numel() > 0:
        vox = torch.floor(pts_w / cfg.voxel_size).long()
        vox = vox - vox.amin(0)
        dims = vox.amax(0) + 1
        key = ((pb * dims[0] + vox[:, 0]) * dims[1] + vox[:, 1]) * dims[2] + vox[:, 2]
        _, inv = torch.unique(key, return_inverse=True)
        V = int(inv.max()) + 1
        cnt = torch.bincount(inv, minlength=V).to(f64)
        vb = torch.zeros(V, dtype=torch.long, device=dev).scatter_(0, inv, pb)
        vmean = torch.zeros(V, 3, dtype=f64, device=dev).index_add_(0, inv, pts_w) / cnt[:, None]
        dev_p = pts_w - vmean[inv]
        vcov = torch.zeros(V, 3, 3, dtype=f64, device=dev).index_add_(
            0, inv, cov_w + dev_p[:, :, None] * dev_p[:, None, :]
        ) / cnt[:, None, None]
        vsem = torch.zeros(V, NUM_CLASSES, dtype=f64, device=dev).index_add_(0, inv, sem_p) / cnt[:, None]
        vfoot = torch.zeros(V, dtype=f64, device=dev).index_add_(0, inv, foot_p) / cnt
        # seeded random subset of at most K voxels per env
        if isinstance(generator, (list, tuple)):
            if len(generator) != B:
                raise ValueError(f"update_map: {len(generator)} generators for a batch of {B} envs")
            # voxels are sorted env-major (the env index leads the key): env b's draws come from its generator
            n_b = torch.bincount(vb, minlength=B).tolist()
            prio = torch.cat([torch.rand(n, generator=g, device=dev, dtype=f64) for n, g in zip(n_b, generator)])
        else:
            prio = torch.rand(V, generator=generator, device=dev, dtype=f64)
        order = torch.argsort(vb.to(f64) * 2.0 + (1.0 - prio))
        vb_sorted = vb[order]
        env_count = torch.bincount(vb, minlength=B)
        env_start = torch.cumsum(env_count, 0) - env_count
        rank = torch.arange(V, device=dev) - env_start[vb_sorted]
        keep = order[rank < min(cfg.max_new_per_frame, N)]
        vb, vmean, vcov, vsem, vfoot = vb[keep], vmean[keep], _sym(vcov[keep]), vsem[keep], vfoot[keep]
    else:
        vfoot = torch.zeros(0, dtype=f64, device=dev)
        vb = torch.zeros(0, dtype=torch.long, device=dev)
        vmean = torch.zeros(0, 3, dtype=f64, device=dev)
        vcov = torch.zeros(0, 3, 3, dtype=f64, device=dev)
        vsem = torch.zeros(0, NUM_CLASSES, dtype=f64, device=dev)
    J = vb.numel()

    # ---- 4: projective association with the existing map -----------------------------------
    flat = {k: m[k].reshape(B * N, *m[k].shape[2:]) for k in ("mean", "cov", "sem", "opacity", "hits", "last_seen", "valid")}
    eb, en = m["valid"].nonzero(as_tuple=True)
    eidx = eb * N + en
    e_mean = flat["mean"].index_select(0, eidx).to(f64)
    e_cam = vecmat3(e_mean - t.index_select(0, eb), R.index_select(0, eb))  # R^T (mu - t)
    e_uv, e_z = project_points(e_cam, K.index_select(0, eb))
    e_col = torch.floor(e_uv[:, 0]).long()
    e_row = torch.floor(e_uv[:, 1]).long()
    e_in = (e_z > cfg.min_depth) & (e_col >= 0) & (e_col < W) & (e_row >= 0) & (e_row < H)
    matched_e = torch.zeros(eidx.numel(), dtype=torch.bool, device=dev)
    match_j = torch.full((J,), -1, dtype=torch.long, device=dev)  # index into the existing list
    zs = 2.0 * cfg.max_depth + 4.0  # key stride: cell * zs + z, with 0 <= z < zs
    if J > 0 and bool(e_in.any()):
        ins = e_in.nonzero(as_tuple=True)[0]
        e_cell = (eb[ins] * H + e_row[ins]) * W + e_col[ins]
        e_key = e_cell.to(f64) * zs + e_z[ins].clamp(0.0, zs - 1.0)
        skey, sorder = torch.sort(e_key)
        s_cell = e_cell[sorder]
        s_list = ins[sorder]  # position in the existing list
        v_cam = vecmat3(vmean - t.index_select(0, vb), R.index_select(0, vb))
        v_uv, v_z = project_points(v_cam, K.index_select(0, vb))
        v_col = torch.floor(v_uv[:, 0]).long().clamp(0, W - 1)
        v_row = torch.floor(v_uv[:, 1]).long().clamp(0, H - 1)
        # the 3x3 neighbourhood as one vectorised search: 9 cells x 2 sorted neighbours (the existing Gaussians
        # just nearer and just farther than the candidate in that cell) per candidate, a (18, J) table of which
        # only the in-image cells that hold an existing Gaussian are searched
        off = torch.tensor([-1, 0, 1], device=dev)
        dy = off.repeat_interleave(3)[:, None]
        dx = off.repeat(3)[:, None]
        r_, c_ = v_row[None] + dy, v_col[None] + dx  # (9, J)
        inb = (r_ >= 0) & (r_ < H) & (c_ >= 0) & (c_ < W)
        cell = ((vb[None] * H + r_) * W + c_).reshape(-1)
        n_cells = B * H * W
        count = torch.bincount(s_cell, minlength=n_cells)
        sel = (inb.reshape(-1) & (count[cell.clamp(0, n_cells - 1)] > 0)).nonzero(as_tuple=True)[0]  # k * J + j
        j_sel = sel % J
        cell_sel = cell[sel]
        q = cell_sel.to(f64) * zs + v_z.clamp(0.0, zs - 1.0)[j_sel]
        pos = _sorted_position(skey, count, q, cell_sel)
        n_sorted = skey.numel()
        cand = torch.cat([pos - 1, pos])
        row = torch.cat([sel, sel + 9 * J])  # flat index into the (18, J) table
        j2 = torch.cat([j_sel, j_sel])
        cc = cand.clamp(0, n_sorted - 1)
        li = s_list.index_select(0, cc)  # position in the existing list
        ok = (cand >= 0) & (cand < n_sorted) & (s_cell.index_select(0, cc) == cell_sel.repeat(2))
        ok = ok & ((e_z.index_select(0, li) - v_z.index_select(0, j2)).abs() < cfg.match_epsilon)
        k = ok.nonzero(as_tuple=True)[0]
        row, li, j2 = row[k], li[k], j2[k]
        dist = torch.full((18 * J,), float("inf"), dtype=f64, device=dev)
        dist[row] = (e_mean.index_select(0, li) - vmean.index_select(0, j2)).norm(dim=-1)
        li_table = torch.zeros(18 * J, dtype=torch.long, device=dev)
        li_table[row] = li
        best_d, arg = dist.reshape(18, J).min(0)
        best = li_table.reshape(18, J).gather(0, arg[None])[0]
        best = torch.where(torch.isfinite(best_d), best, torch.full_like(best, -1))
        match_j = best

    # ---- fusion (information form, float64) ---------------------------------------------------
    mj = (match_j >= 0).nonzero(as_tuple=True)[0]
    if mj.numel() > 0:
        tgt = match_j[mj]
        uniq, tinv = torch.unique(tgt, return_inverse=True)
        gi = eidx.index_select(0, uniq)
        nu = uniq.numel()
        lam_all = inv3(torch.cat([flat["cov"].index_select(0, gi).to(f64), vcov.index_select(0, mj)], 0))
        mean_all = torch.cat([e_mean.index_select(0, uniq), vmean.index_select(0, mj)], 0)
        info_all = (lam_all * mean_all[:, None, :]).sum(-1)  # Lambda mu
        lam = lam_all[:nu].index_add_(0, tinv, lam_all[nu:])
        info = info_all[:nu].index_add_(0, tinv, info_all[nu:])
        fused = _sym(inv3(lam))
        new_mean = (fused * info[:, None, :]).sum(-1)
        # extent floor: repeated views shrink the uncertainty, but not the surface patch a Gaussian
        # stands for; keep every axis at least the finest lateral footprint among its observations,
        # or a long static observation leaves holes between shrunken splats.
        floor = torch.full((uniq.numel(),), float("inf"), dtype=f64, device=dev).scatter_reduce_(
            0, tinv, vfoot[mj], reduce="amin"
        )
        lift = (floor * floor - min_eigenvalue_sym3(fused)).clamp_min(0.0)
        new_cov = fused + lift[:, None, None] * torch.eye(3, dtype=f64, device=dev)
        n_new = torch.zeros(uniq.numel(), dtype=f64, device=dev).index_add_(0, tinv, torch.ones_like(tinv, dtype=f64))
        sem_sum = torch.zeros(uniq.numel(), NUM_CLASSES, dtype=f64, device=dev).index_add_(0, tinv, vsem[mj])
        hits = flat["hits"].index_select(0, gi)
        w = hits.to(f64).clamp_max(cfg.sem_memory)
        new_sem = (w[:, None] * flat["sem"].index_select(0, gi).to(f64) + sem_sum) / (w + n_new)[:, None]
        flat["mean"][gi] = new_mean.to(flat["mean"].dtype)
        flat["cov"][gi] = new_cov.to(flat["cov"].dtype)
        flat["sem"][gi] = new_sem.to(flat["sem"].dtype)
        flat["hits"][gi] = hits + 1
        flat["last_seen"][gi] = frame.index_select(0, eb.index_select(0, uniq))
        flat["opacity"][gi] = (flat["opacity"][gi] + cfg.opacity_gain).clamp_max(1.0)
        matched_e[uniq] = True

    # ---- 5: visibility pruning -----------------------------------------------------------------
    if eidx.numel() > 0:
        dmin = _min_pool_valid_depth(dclean, dvalid, cfg.prune_window)
        r_ = e_row.clamp(0, H - 1)
        c_ = e_col.clamp(0, W - 1)
        seen = dmin[eb, r_, c_]
        margin = cfg.prune_sigmas * sigma_axial(e_z, cfg.eta, cfg.beta) + cfg.prune_margin
        free = e_in & ~matched_e & torch.isfinite(seen) & (seen > e_z + margin)
        if bool(free.any()):
            gi = eidx[free]
            op = flat["opacity"][gi] - cfg.prune_decay
            flat["opacity"][gi] = op.clamp_min(0.0)
            flat["valid"][gi] = op > 1e-6

    # ---- 6: append unmatched candidates, evicting stalest / least-seen when full --------------
    uj = (match_j < 0).nonzero(as_tuple=True)[0]
    dropped = m["dropped"][:, 0].clone()
    if uj.numel() > 0:
        ub = vb[uj]
        cnt_b = torch.bincount(ub, minlength=B)
        kmax = int(cnt_b.max())
        valid2 = flat["valid"].reshape(B, N)
        # eviction key: free slots first, then smallest last_seen, ties broken by fewest hits
        hits2 = flat["hits"].reshape(B, N).to(f64)
        evict_key = flat["last_seen"].reshape(B, N).to(f64) + hits2 / (hits2 + 1.0)
        evict_key = torch.where(valid2, evict_key, torch.full_like(evict_key, -1.0))
        slots = torch.topk(evict_key, kmax, dim=1, largest=False, sorted=True).indices  # (B, kmax)
        order = torch.argsort(ub, stable=True)
        ub_s = ub[order]
        start = torch.cumsum(cnt_b, 0) - cnt_b
        rank = torch.arange(uj.numel(), device=dev) - start[ub_s]
        src = uj[order]
        slot = slots[ub_s, rank]
        gi = ub_s * N + slot
        was_valid = flat["valid"][gi]
        dropped = dropped + torch.bincount(ub_s[was_valid], minlength=B)
        flat["mean"][gi] = vmean[src].to(flat["mean"].dtype)
        flat["cov"][gi] = vcov[src].to(flat["cov"].dtype)
        flat["sem"][gi] = vsem[src].to(flat["sem"].dtype)
        flat["opacity"][gi] = cfg.opacity_init
        flat["hits"][gi] = 1
        flat["last_seen"][gi] = frame[ub_s]
        flat["valid"][gi] = True

    for k, v in flat.items():
        m[k] = v.reshape(B, N, *v.shape[1:])
    m["dropped"] = dropped[:, None]
    return m.reshape(lead)
