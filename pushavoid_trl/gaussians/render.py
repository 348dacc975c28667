"""Pure-PyTorch EWA splatting of the semantic Gaussian map (no CUDA rasteriser on these machines).

Per Gaussian: world -> camera, 2D covariance ``J W Sigma W^T J^T`` (J the Jacobian of the pinhole
projection at the mean) plus a screen-space low-pass filter of ``filter_var`` px^2 (the EWA
resampling filter, as in 3DGS), conic = its inverse, footprint radius 3 sigma (capped at
``max_radius`` px). The splats are depth-sorted once and their footprints emitted as fragments
(pixel, alpha) in that order; a stable sort by pixel groups them front to back per pixel, and they
are composited with ``T_k = prod_{l<k} (1 - alpha_l)``,
``w_k = alpha_k T_k``, as a segmented cumulative sum: no per-pixel or per-Gaussian Python loop,
and work proportional to the number of valid Gaussians and their footprints.

Channels (working resolution, then area-pooled):
- 0 depth: expected depth of the first surface, ``sum w z / sum w``; where the accumulated weight
  ``sum w`` is below ``min_coverage`` (nothing rendered) it is ``background_depth`` (default 0.0,
  the sensor's "no return"). Pooling weights depth by coverage, so an empty cell is background too.
- 1..3 fruit, flexible, rigid: ``sum w s_c``. They fade to 0 where nothing is rendered; the missing
  mass ``1 - sum_c`` is the background probability.
An empty map renders exactly the background (depth ``background_depth``, probabilities 0), no NaN.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from pushavoid_trl.conventions.camera import project_points, scale_intrinsics
from pushavoid_trl.gaussians.geometry import vecmat3


@dataclass(frozen=True)
class RenderConfig:
    work_hw: tuple[int, int] = (40, 40)
    out_hw: tuple[int, int] = (10, 10)
    filter_var: float = 0.1  # px^2, EWA low-pass filter at the working resolution
    max_radius: int = 8  # px, footprint cap (memory bound); larger splats are truncated
    alpha_min: float = 1.0 / 255.0
    alpha_max: float = 0.99
    near: float = 0.02  # m
    min_coverage: float = 1e-3
    background_depth: float = 0.0

    def __post_init__(self) -> None:
        if len(self.work_hw) != 2 or min(self.work_hw) < 1:
            raise ValueError(f"RenderConfig.work_hw must be (H, W) >= 1, got {self.work_hw}")
        if len(self.out_hw) != 2 or min(self.out_hw) < 1:
            raise ValueError(f"RenderConfig.out_hw must be (H, W) >= 1, got {self.out_hw}")


def render_gaussians(
    mean: torch.Tensor,
    cov: torch.Tensor,
    sem: torch.Tensor,
    opacity: torch.Tensor,
    valid: torch.Tensor,
    pose: torch.Tensor,
    K: torch.Tensor,
    image_hw: tuple[int, int],
    cfg: RenderConfig = RenderConfig(),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Render maps (*L, N, ...) from cameras (*L, 4, 4) with intrinsics ``K`` (*L, 3, 3) of an
    ``image_hw`` camera. Returns ``(full, coverage)``: full (*L, 4, Hw, Ww) at ``cfg.work_hw`` and
    coverage (*L, Hw, Ww) = accumulated weight. Use :func:`pool_render` for the 10x10 grid."""
    lead = mean.shape[:-2]
    N = mean.shape[-2]
    for name, t, tail in (
        ("cov", cov, (N, 3, 3)),
        ("sem", sem, (N, 4)),
        ("opacity", opacity, (N,)),
        ("valid", valid, (N,)),
        ("pose", pose, (4, 4)),
        ("K", K, (3, 3)),
    ):
        if tuple(t.shape) != (*lead, *tail):
            raise ValueError(f"render_gaussians: {name} has shape {tuple(t.shape)}, expected {(*lead, *tail)}")
    B = max(1, int(torch.Size(lead).numel()))
    Hw, Ww = cfg.work_hw
    dt = mean.dtype
    dev = mean.device
    mean = mean.reshape(B, N, 3)
    Kw = scale_intrinsics(K.reshape(B, 3, 3).to(dt), image_hw, cfg.work_hw)
    pose = pose.reshape(B, 4, 4).to(dt)
    op_flat = opacity.reshape(B * N).to(dt)
    sel = valid.reshape(B * N) & (op_flat > 0)
    gi = sel.nonzero(as_tuple=True)[0]  # flat (env, slot) index of the drawn Gaussians
    P = B * Hw * Ww
    acc = torch.zeros(P, 5, dtype=dt, device=dev)  # sum w z, sum w s1..s3, sum w
    if gi.numel() > 0:
        # index_select on flat tensors throughout: much faster than advanced indexing on CPU
        gb = torch.div(gi, N, rounding_mode="floor")
        # contiguous pose parts first: index_select on a strided view is 15-20x slower (same values)
        R = pose[:, :3, :3].contiguous().index_select(0, gb)  # (G, 3, 3)
        xc = vecmat3(mean.reshape(B * N, 3).index_select(0, gi) - pose[:, :3, 3].contiguous().index_select(0, gb), R)
        Kg = Kw.index_select(0, gb)
        uv, z = project_points(xc, Kg)
        front = z > cfg.near
        fx, fy = Kg[:, 0, 0], Kg[:, 1, 1]
        zc = z.clamp_min(cfg.near)
        # rows of T = J R^T (J: Jacobian of the projection at the mean); R^T row k = column k of R
        t0 = (fx / zc)[:, None] * R[:, :, 0] - (fx * xc[:, 0] / (zc * zc))[:, None] * R[:, :, 2]
        t1 = (fy / zc)[:, None] * R[:, :, 1] - (fy * xc[:, 1] / (zc * zc))[:, None] * R[:, :, 2]
        cg = cov.reshape(B * N, 3, 3).index_select(0, gi).to(dt)
        s0 = vecmat3(t0, cg)
        s1 = vecmat3(t1, cg)
        a = (s0 * t0).sum(-1) + cfg.filter_var
        b = (s0 * t1).sum(-1)
        c = (s1 * t1).sum(-1) + cfg.filter_var
        det = (a * c - b * b).clamp_min(1e-12)
        # axis-aligned bounding box of the 3-sigma ellipse (exact: sqrt of the 2D variances), capped at max_radius px
        ex = (3.0 * a.sqrt()).clamp_max(float(cfg.max_radius))
        ey = (3.0 * c.sqrt()).clamp_max(float(cfg.max_radius))
        finite = front & torch.isfinite(uv).all(-1)
        uvs = torch.where(finite[:, None], uv, torch.full_like(uv, -1e6))
        x0 = torch.floor(uvs[:, 0] - ex).clamp(0, Ww).long()
        x1 = torch.floor(uvs[:, 0] + ex).clamp(-1, Ww - 1).long()
        y0 = torch.floor(uvs[:, 1] - ey).clamp(0, Hw).long()
        y1 = torch.floor(uvs[:, 1] + ey).clamp(-1, Hw - 1).long()
        nx = (x1 - x0 + 1).clamp_min(0)
        ny = (y1 - y0 + 1).clamp_min(0)
        counts = nx * ny  # 0 for splats that miss the image or lie behind the camera
        keep = (counts > 0).nonzero(as_tuple=True)[0]
        if keep.numel() > 0:
            # depth-sort the splats once; fragments are emitted in that order, so a stable sort by
            # pixel afterwards leaves every pixel's fragments front to back (no float key sort)
            keep = keep.index_select(0, torch.argsort(z.index_select(0, keep)))
            inv_det = 1.0 / det
            # per-splat tables in depth order: offsets of the box's first pixel centre from the
            # mean, the conic as power = ca du^2 + cb du dv + cc dv^2, opacity; box width and the
            # flat index of the box's first pixel
            geo = torch.stack(
                [x0.to(dt) + 0.5 - uv[:, 0], y0.to(dt) + 0.5 - uv[:, 1], -0.5 * c * inv_det, b * inv_det,
                 -0.5 * a * inv_det, op_flat.index_select(0, gi)], dim=-1,
            ).index_select(0, keep)
            ints = torch.stack([nx, (gb * Hw + y0) * Ww + x0], dim=-1).index_select(0, keep)
            sg = sem.reshape(B * N, -1).index_select(0, gi)[:, 1:4].to(dt)
            feats = torch.cat([z[:, None], sg, torch.ones_like(z)[:, None]], dim=1).index_select(0, keep)
            counts = counts.index_select(0, keep)
            start = torch.cumsum(counts, 0) - counts
            gid = torch.repeat_interleave(torch.arange(keep.numel(), device=dev), counts)
            local = torch.arange(gid.numel(), device=dev) - start.index_select(0, gid)
            ig = ints.index_select(0, gid)
            iy = torch.div(local, ig[:, 0], rounding_mode="floor")
            ix = local - iy * ig[:, 0]
            g = geo.index_select(0, gid)
            du = ix.to(dt) + g[:, 0]
            dv = iy.to(dt) + g[:, 1]
            power = g[:, 2] * du * du + g[:, 3] * du * dv + g[:, 4] * dv * dv
            alpha = (g[:, 5] * torch.exp(power)).clamp_max(cfg.alpha_max)
            alpha = torch.where(alpha >= cfg.alpha_min, alpha, torch.zeros_like(alpha))
            pix = ig[:, 1] + iy * Ww + ix
            # fragments were emitted front to back; a stable sort by pixel keeps that order within
            # each pixel. Small integer keys sort several times faster (radix sort).
            key_dtype = torch.int16 if P < 2**15 else (torch.int32 if P < 2**31 else torch.int64)
            _, order = torch.sort(pix.to(key_dtype), stable=True)
            pix = pix.index_select(0, order)
            alpha = alpha.index_select(0, order)
            gid = gid.index_select(0, order)
            # exclusive cumulative log-transmittance; float64 because the running sum spans every
            # pixel of the batch and the per-segment subtraction would cancel float32 digits
            la = torch.log1p(-alpha.double())
            cs = torch.cumsum(la, 0) - la
            _, seg_counts = torch.unique_consecutive(pix, return_counts=True)
            seg_start = torch.cumsum(seg_counts, 0) - seg_counts
            cs = cs - torch.repeat_interleave(cs.index_select(0, seg_start), seg_counts)
            w = alpha * torch.exp(cs).to(dt)
            acc.index_add_(0, pix, w[:, None] * feats.index_select(0, gid))
    acc = acc.reshape(B, Hw, Ww, 5).permute(0, 3, 1, 2)  # (B, 5, Hw, Ww)
    cover = acc[:, 4]
    has = cover > cfg.min_coverage
    depth = torch.where(has, acc[:, 0] / cover.clamp_min(1e-12), torch.full_like(cover, cfg.background_depth))
    full = torch.cat([depth[:, None], acc[:, 1:4]], dim=1)
    return full.reshape(*lead, 4, Hw, Ww), cover.reshape(*lead, Hw, Ww)


def pool_render(full: torch.Tensor, coverage: torch.Tensor, cfg: RenderConfig = RenderConfig()) -> torch.Tensor:
    """Area-pool (*L, 4, Hw, Ww) to (*L, 4, *out_hw): probabilities by plain area mean, depth by a
    coverage-weighted mean (background where a cell holds nothing), so edges do not drag depth to 0."""
    lead = full.shape[:-3]
    Hw, Ww = full.shape[-2:]
    f = full.reshape(-1, 4, Hw, Ww)
    cv = coverage.reshape(-1, 1, Hw, Ww).clamp(0.0, 1.0)
    probs = F.adaptive_avg_pool2d(f[:, 1:], cfg.out_hw)
    wz = F.adaptive_avg_pool2d(f[:, :1] * cv, cfg.out_hw)
    wc = F.adaptive_avg_pool2d(cv, cfg.out_hw)
    depth = torch.where(wc > cfg.min_coverage, wz / wc.clamp_min(1e-12), torch.full_like(wc, cfg.background_depth))
    return torch.cat([depth, probs], dim=1).reshape(*lead, 4, *cfg.out_hw)
