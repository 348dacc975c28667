"""Per-pixel class probabilities: the stand-in for the paper's MT-WavYOLO detector.

``Segmenter`` is the small interface a learned model can implement later: it maps
(depth, rgb or None, geom ids) to (..., H, W, 4) probabilities over
(background, fruit, flexible, rigid). ``SimSegmenter`` reads the simulator's geom-id image and
applies a configurable noise model, so classification uncertainty really reaches the map.
"""
from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from pushavoid_trl.conventions.camera import BETA, ETA
from pushavoid_trl.conventions.classes import BACKGROUND, FLEXIBLE, FRUIT, NUM_CLASSES, RIGID


class Segmenter(abc.ABC):
    """depth (..., H, W), rgb (..., H, W, 3) or None, ids (..., H, W) int -> probs (..., H, W, 4)."""

    @abc.abstractmethod
    def __call__(self, depth: torch.Tensor, rgb: torch.Tensor | None, ids: torch.Tensor) -> torch.Tensor: ...

    def corrupt_depth(self, depth: torch.Tensor) -> torch.Tensor:
        """Sensor-noise model applied to the depth that feeds the map; identity by default."""
        return depth


@dataclass(frozen=True)
class SegmenterNoise:
    """Noise of :class:`SimSegmenter`. Defaults are mild; :meth:`off` gives exact one-hot output.

    - ``confusion``: a flexible (rigid) pixel moves up to this share of its mass to rigid (flexible),
      drawn per frame and object class (a detector's bias is coherent over a branch, not per pixel).
    - ``flip_prob``: per pixel, the flexible/rigid label is swapped outright with this probability.
    - ``boundary_blur``: std (px) of a Gaussian blur of the probabilities: soft class boundaries.
    - ``fruit_drop_prob``: per frame, all fruit pixels are reported as background (missed detection).
    - ``depth_noise_scale``: depth += N(0, (scale * (eta d^2 + beta))^2), Eq. (1); the paper's
      coefficients are a conservative bound, so the default draws a third of it.
    """

    confusion: float = 0.1
    flip_prob: float = 0.01
    boundary_blur: float = 0.5
    fruit_drop_prob: float = 0.05
    depth_noise_scale: float = 0.3
    eta: float = ETA
    beta: float = BETA

    @classmethod
    def off(cls) -> "SegmenterNoise":
        return cls(confusion=0.0, flip_prob=0.0, boundary_blur=0.0, fruit_drop_prob=0.0, depth_noise_scale=0.0)

    def __post_init__(self) -> None:
        for name in ("confusion", "flip_prob", "fruit_drop_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"SegmenterNoise.{name} must be in [0, 1], got {v}")
        for name in ("boundary_blur", "depth_noise_scale"):
            if getattr(self, name) < 0:
                raise ValueError(f"SegmenterNoise.{name} must be >= 0, got {getattr(self, name)}")


class SimSegmenter(Segmenter):
    """Geom id -> class lookup (``geom_classes`` (ngeom,) int64), then the noise model.

    Ids outside [0, ngeom) (MuJoCo's -1 background) are background. All randomness comes from
    ``self.generator``, seeded at construction and by :meth:`set_seed`.
    """

    def __init__(self, geom_classes: torch.Tensor, noise: SegmenterNoise | None = None, seed: int = 0,
                 num_envs: int | None = None) -> None:
        geom_classes = torch.as_tensor(geom_classes, dtype=torch.int64)
        if geom_classes.ndim != 1:
            raise ValueError(f"geom_classes must be 1-D (ngeom,), got shape {tuple(geom_classes.shape)}")
        if geom_classes.numel() and (geom_classes.min() < 0 or geom_classes.max() >= NUM_CLASSES):
            raise ValueError(f"geom_classes values must be in [0, {NUM_CLASSES}), got {geom_classes.unique().tolist()}")
        # slot 0 of the table is "not a geom" (id -1 and out-of-range ids)
        self.table = torch.cat([torch.tensor([BACKGROUND]), geom_classes])
        self.noise = noise if noise is not None else SegmenterNoise()
        self.generator = torch.Generator()
        # a batch of num_envs envs: env i draws from its own generator seeded seed + i, so that env i of a
        # batched env sees the same noise as a single env seeded seed + i
        self.generators = None if num_envs is None else [torch.Generator() for _ in range(int(num_envs))]
        self.set_seed(seed)

    def set_seed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))
        for i, g in enumerate(self.generators or ()):
            g.manual_seed(int(seed) + i)

    def _draw(self, fn, shape: tuple[int, ...], envs: list[int] | None) -> torch.Tensor:
        """``fn(shape, generator=...)``; batched, one draw per env of the leading dim from that env's generator."""
        if self.generators is None:
            return fn(shape, generator=self.generator)
        envs = list(range(len(self.generators))) if envs is None else envs
        if len(shape) == 0 or shape[0] != len(envs):
            raise ValueError(f"a segmenter of {len(self.generators)} envs got a batch of shape {tuple(shape)} "
                             f"for envs {envs}")
        return torch.stack([fn(tuple(shape[1:]), generator=self.generators[i]) for i in envs])

    def classes(self, ids: torch.Tensor) -> torch.Tensor:
        ids = ids.long()
        n = self.table.numel() - 1
        idx = torch.where((ids >= 0) & (ids < n), ids + 1, torch.zeros_like(ids))
        return self.table.to(ids.device)[idx]

    def __call__(self, depth: torch.Tensor, rgb: torch.Tensor | None, ids: torch.Tensor,
                 envs: list[int] | None = None) -> torch.Tensor:
        """``envs``: which envs of a batched segmenter the leading dim holds (default: all, in order)."""
        del rgb  # the simulator's ids are the ground truth; rgb is for a learned segmenter
        if ids.shape != depth.shape:
            raise ValueError(f"segmentation ids {tuple(ids.shape)} and depth {tuple(depth.shape)} must match")
        cls = self.classes(ids)
        probs = F.one_hot(cls, NUM_CLASSES).to(torch.float32)
        nz = self.noise
        lead = cls.shape[:-2]
        if nz.fruit_drop_prob > 0:
            drop = self._draw(torch.rand, tuple(lead), envs) < nz.fruit_drop_prob
            fruit = probs[..., FRUIT : FRUIT + 1] * drop[..., None, None, None]
            probs = probs.clone()
            probs[..., BACKGROUND : BACKGROUND + 1] += fruit
            probs[..., FRUIT : FRUIT + 1] -= fruit
        if nz.flip_prob > 0:
            flip = (self._draw(torch.rand, tuple(cls.shape), envs) < nz.flip_prob)[..., None]
            swapped = probs.clone()
            swapped[..., FLEXIBLE], swapped[..., RIGID] = probs[..., RIGID], probs[..., FLEXIBLE]
            probs = torch.where(flip, swapped, probs)
        if nz.confusion > 0:
            c = self._draw(torch.rand, (*lead, 2), envs) * nz.confusion  # per frame: flex->rigid, rigid->flex
            c_fr = c[..., 0, None, None]
            c_rf = c[..., 1, None, None]
            pf, pr = probs[..., FLEXIBLE], probs[..., RIGID]
            probs = probs.clone()
            probs[..., FLEXIBLE] = pf * (1 - c_fr) + pr * c_rf
            probs[..., RIGID] = pr * (1 - c_rf) + pf * c_fr
        if nz.boundary_blur > 0:
            probs = _gaussian_blur_hw(probs, nz.boundary_blur)
        return probs / probs.sum(-1, keepdim=True).clamp_min(1e-12)

    def corrupt_depth(self, depth: torch.Tensor, envs: list[int] | None = None) -> torch.Tensor:
        s = self.noise.depth_noise_scale
        if s == 0:
            return depth
        sigma = s * (self.noise.eta * depth * depth + self.noise.beta)
        noisy = depth + sigma * self._draw(torch.randn, tuple(depth.shape), envs).to(depth)
        # "no return" (0) and invalid values stay what they were; noise never makes depth negative
        ok = torch.isfinite(depth) & (depth > 0)
        return torch.where(ok, noisy.clamp_min(1e-4), depth)


def _gaussian_blur_hw(probs: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur over the (H, W) dims of (..., H, W, C), reflect-padded."""
    r = max(1, int(math.ceil(2.5 * sigma)))
    x = torch.arange(-r, r + 1, dtype=probs.dtype)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    lead = probs.shape[:-3]
    H, W, C = probs.shape[-3:]
    p = probs.reshape(-1, H, W, C).permute(0, 3, 1, 2).reshape(-1, 1, H, W)
    pad_w = min(r, W - 1)
    pad_h = min(r, H - 1)
    kw = k[r - pad_w : r + pad_w + 1] if pad_w < r else k
    kh = k[r - pad_h : r + pad_h + 1] if pad_h < r else k
    p = F.conv2d(F.pad(p, (pad_w, pad_w, 0, 0), mode="reflect") if pad_w else p, (kw / kw.sum()).view(1, 1, 1, -1))
    p = F.conv2d(F.pad(p, (0, 0, pad_h, pad_h), mode="reflect") if pad_h else p, (kh / kh.sum()).view(1, 1, -1, 1))
    return p.reshape(-1, C, H, W).permute(0, 2, 3, 1).reshape(*lead, H, W, C)
