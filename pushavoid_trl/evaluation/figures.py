"""Figure 12 (four metric panels with CI error bars), the map figure and the frames of the episode video.

The episode video itself (third-person view, depth, map render, overlay) is :mod:`.video`; the panels it
uses (``colorize_depth``, ``render_gaussian_obs``) and the two-panel ``write_episode_video`` (for episode
functions that return frames; it writes through the same ``EpisodeVideoWriter``) are here.
``video_extension()`` picks MP4 when ``imageio-ffmpeg`` (a project dependency) imports, else GIF through pillow.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: the evaluator runs on machines without a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

PANELS = (
    ("grasp", "(a) Grasp success (%)", True),
    ("harvest", "(b) Harvest success (%)", True),
    ("collision", "(c) Collision rate among harvests (%)", True),
    ("time", "(d) Average time per fruit (s)", False),
)

# Class colours of the map render channels (fruit, flexible, rigid), RGB in [0, 1].
CLASS_RGB = np.array([[0.90, 0.15, 0.10], [0.20, 0.75, 0.20], [0.45, 0.35, 0.25]])


def figure12(
    table3: pd.DataFrame,
    pooled: pd.DataFrame,
    path: str | Path,
    methods: Sequence[str] | None = None,
    scenarios: Sequence[str] | None = None,
    dpi: int = 120,
) -> Path:
    """Grouped bars per scenario plus the pooled group, one bar per method, 95% CI error bars.

    ``table3`` and ``pooled`` are the DataFrames of :mod:`pushavoid_trl.evaluation.tables`.
    """
    methods = list(methods) if methods is not None else list(dict.fromkeys(pooled["method"]))
    scenarios = list(scenarios) if scenarios is not None else list(dict.fromkeys(table3["scenario"]))
    groups = [*scenarios, "pooled"]
    frames = {s: table3[table3["scenario"] == s] for s in scenarios} | {"pooled": pooled}
    fig, axes = plt.subplots(2, 2, figsize=(12, 8), constrained_layout=True)
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(groups))
    colors = plt.get_cmap("tab10")(np.arange(len(methods)) % 10)
    for ax, (name, title, is_rate) in zip(axes.ravel(), PANELS):
        val, lo, hi = ("rate", "lo", "hi") if is_rate else ("mean", "lo", "hi")
        scale = 100.0 if is_rate else 1.0
        for j, m in enumerate(methods):
            v, e_lo, e_hi = [], [], []
            for g in groups:
                row = frames[g][frames[g]["method"] == m]
                if row.empty:
                    v.append(np.nan), e_lo.append(0.0), e_hi.append(0.0)
                    continue
                c, l_, h_ = (float(row.iloc[0][f"{name}_{k}"]) * scale for k in (val, lo, hi))
                v.append(c)
                # NaN bounds (n < 2 for time, n = 0 for rates) draw no error bar rather than failing.
                # Clamped at 0: a Wilson bound at 0% or 100% can land a rounding error beyond the estimate,
                # and a degenerate t interval (all times equal) is exactly the estimate.
                e_lo.append(max(c - l_, 0.0) if np.isfinite(l_) and np.isfinite(c) else 0.0)
                e_hi.append(max(h_ - c, 0.0) if np.isfinite(h_) and np.isfinite(c) else 0.0)
            ax.bar(x + (j - (len(methods) - 1) / 2) * width, v, width, yerr=[e_lo, e_hi], capsize=3,
                   label=m, color=colors[j], edgecolor="black", linewidth=0.5)
        ax.set_xticks(x, groups, rotation=15)
        ax.set_title(title)
        if is_rate:
            ax.set_ylim(0, 105)
        ax.grid(axis="y", alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside upper center", ncols=max(len(methods), 1))
    fig.supxlabel("Error bars: Wilson 95% CI (rates, z = 1.96), t-based 95% CI (time)", fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------------------
# Video
# --------------------------------------------------------------------------------------------------


def video_extension() -> str:
    """``.mp4`` when imageio's ffmpeg plugin is importable, else ``.gif`` (pillow)."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return ".gif"
    return ".mp4"


def _to_uint8_rgb(frame: np.ndarray, name: str) -> np.ndarray:
    f = np.asarray(frame)
    if f.ndim == 2:
        f = np.repeat(f[..., None], 3, axis=-1)
    if f.ndim != 3 or f.shape[-1] not in (3, 4):
        raise ValueError(f"{name}: expected (H, W), (H, W, 3) or (H, W, 4), got {f.shape}")
    f = f[..., :3]
    if f.dtype != np.uint8:
        f = (np.clip(f.astype(np.float64), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return f


def colorize_depth(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8, near = bright; 0 (no return) stays black."""
    d = np.asarray(depth, dtype=np.float64)
    valid = d > 0
    top = max_depth if max_depth is not None else (d[valid].max() if valid.any() else 1.0)
    img = plt.get_cmap("viridis_r")(np.clip(d / max(top, 1e-6), 0, 1))[..., :3]
    img[~valid] = 0.0
    return _to_uint8_rgb(img, "depth")


def render_gaussian_obs(gaussian_obs: np.ndarray) -> np.ndarray:
    """The policy's (4, h, w) map render (depth, fruit, flexible, rigid) -> (h, w, 3) uint8.

    Each pixel takes the colour of its most probable class, shaded by depth (near = brighter).
    """
    g = np.asarray(gaussian_obs, dtype=np.float64)
    if g.ndim != 3 or g.shape[0] != 4:
        raise ValueError(f"gaussian_obs: expected (4, h, w), got {g.shape}")
    depth, probs = g[0], np.clip(g[1:], 0.0, 1.0)
    rgb = np.einsum("chw,cr->hwr", probs, CLASS_RGB) / np.maximum(probs.sum(0), 1e-6)[..., None]
    occupied = probs.sum(0) > 1e-6
    d_valid = depth[depth > 0]
    shade = np.ones_like(depth)
    if d_valid.size:
        shade = 1.0 - 0.6 * np.clip((depth - d_valid.min()) / max(np.ptp(d_valid), 1e-6), 0, 1)
    rgb = rgb * shade[..., None]
    rgb[~occupied] = 0.0
    return _to_uint8_rgb(rgb, "gaussian_obs")


def side_by_side(camera: np.ndarray, map_frame: np.ndarray) -> np.ndarray:
    """Scale the map frame (nearest neighbour, keeping its pixels visible) to the camera's height."""
    cam = _to_uint8_rgb(camera, "camera frame")
    mp = _to_uint8_rgb(map_frame, "map frame")
    rep = max(1, int(round(cam.shape[0] / mp.shape[0])))
    mp = np.repeat(np.repeat(mp, rep, axis=0), rep, axis=1)
    h = max(cam.shape[0], mp.shape[0])
    pad = lambda a: np.pad(a, ((0, h - a.shape[0]), (0, 0), (0, 0)))  # noqa: E731
    sep = np.full((h, 2, 3), 255, np.uint8)
    return np.concatenate([pad(cam), sep, pad(mp)], axis=1)


def write_episode_video(
    camera_frames: Sequence[np.ndarray],
    map_frames: Sequence[np.ndarray],
    path: str | Path,
    fps: float = 10.0,
) -> Path:
    """Write one episode: camera frame beside the map render, per step. The suffix picks the format."""
    if len(camera_frames) != len(map_frames) or not camera_frames:
        raise ValueError(f"need as many camera as map frames (> 0), got {len(camera_frames)} and {len(map_frames)}")
    from pushavoid_trl.evaluation.video import EpisodeVideoWriter  # the one video writer (atomic, mp4/gif)

    with EpisodeVideoWriter(path, fps=fps) as writer:
        for c, m in zip(camera_frames, map_frames):
            writer.append(side_by_side(c, m))
    return writer.path


# --------------------------------------------------------------------------------------------------
# The map as ellipses
# --------------------------------------------------------------------------------------------------

# (title, horizontal axis, vertical axis, depth axis, nearer = larger depth coordinate?, flip horizontal?)
MAP_VIEWS = {
    "top": ("top (x-y, looking down)", 0, 1, 2, True, False),
    "front": ("front (y-z, looking along +x as the robot does)", 1, 2, 0, False, True),  # +y is on the left
    "side": ("side (x-z, looking along +y)", 0, 2, 1, False, False),
}


def map_figure(map_td, path: str | Path, views: Sequence[str] = ("top", "front"), n_sigma: float = 2.0,
               dpi: int = 120, title: str | None = None) -> Path:
    """The semantic Gaussian map as ellipses, coloured by most probable class, one panel per view.

    Each valid Gaussian is the ``n_sigma`` ellipse of its covariance marginalised onto the view plane (the
    2x2 block of the two axes shown), face alpha from its opacity, drawn far to near. ``map_td`` is one
    unbatched map (``gaussians/*``, or a tensordict holding it under ``gaussians``, or :func:`read_ply`'s)."""
    from matplotlib.collections import EllipseCollection
    from matplotlib.patches import Patch

    from pushavoid_trl.gaussians.ply import CLASS_RGB as PLY_RGB, _map_arrays
    from pushavoid_trl.conventions.classes import NAMES

    bad = [v for v in views if v not in MAP_VIEWS]
    if bad or not views:
        raise ValueError(f"map_figure: views {list(views)}; expected some of {sorted(MAP_VIEWS)}")
    g = _map_arrays(map_td)
    n = len(g["mean"])
    cls = g["sem"].argmax(-1) if n else np.zeros(0, int)
    fig, axes = plt.subplots(1, len(views), figsize=(5.2 * len(views), 5.0), constrained_layout=True, squeeze=False)
    for ax, view in zip(axes[0], views):
        label, i, j, k, near_is_high, flip = MAP_VIEWS[view]
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
        ax.set_aspect("equal")
        ax.set_facecolor("white")
        ax.grid(alpha=0.3)
        if n == 0:
            ax.text(0.5, 0.5, "empty map", ha="center", va="center", transform=ax.transAxes)
            continue
        c2 = g["cov"][:, [i, j]][:, :, [i, j]]
        var, vec = np.linalg.eigh(c2)  # ascending: column 1 is the major axis
        var = np.clip(var, 0.0, None)
        angle = np.degrees(np.arctan2(vec[:, 1, 1], vec[:, 0, 1]))
        order = np.argsort(g["mean"][:, k] if near_is_high else -g["mean"][:, k])  # far first, near on top
        rgba = np.concatenate([PLY_RGB[cls], np.clip(0.15 + 0.6 * g["opacity"], 0, 1)[:, None]], -1)
        ec = EllipseCollection(2 * n_sigma * np.sqrt(var[order, 1]), 2 * n_sigma * np.sqrt(var[order, 0]),
                               angle[order], units="xy", offsets=g["mean"][order][:, [i, j]],
                               offset_transform=ax.transData, facecolors=rgba[order], edgecolors="none")
        ax.add_collection(ec)
        lo, hi = g["mean"][:, [i, j]].min(0), g["mean"][:, [i, j]].max(0)
        pad = 0.05 * max(float((hi - lo).max()), 0.1)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        if flip:
            ax.invert_xaxis()
    counts = np.bincount(cls, minlength=len(NAMES)) if n else np.zeros(len(NAMES), int)
    handles = [Patch(color=PLY_RGB[c], label=f"{NAMES[c]} ({counts[c]})") for c in range(len(NAMES))]
    fig.legend(handles=handles, loc="outside lower center", ncols=len(NAMES), fontsize=9)
    fig.suptitle(title or f"semantic Gaussian map: {n} Gaussians, {n_sigma:g}-sigma ellipses", fontsize=11)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
