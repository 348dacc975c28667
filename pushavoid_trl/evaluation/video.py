"""The episode video: a third-person view of the scene beside the eye-in-hand depth and the map's render.

One frame per step (:func:`compose_frame`)::

    +-------------------------+-------------------------+------------------+
    | third-person RGB        | eye-in-hand depth       | map render       |
    | (fixed camera, 320x240) | (64x40 at 6x, near=light)| (10x10 at 24x)  |
    +-------------------------+-------------------------+------------------+
    | method | scenario | step | phase | reward                              |
    | shield mask over the 8 primitives (green = feasible, red = masked,     |
    | grey = shield off), the executed primitive outlined                    |
    +------------------------------------------------------------------------+

The third-person view is ``HarvestTask.render_overview`` (the ``overview`` camera beside the row, which sees
the arm, the branches, the fruit and the bin). It is RGB and needs OpenGL (EGL here). Without it the video
keeps the other two panels: :class:`ThirdPersonCamera` catches the renderer's failure once and says why,
and the caller warns once (``ThirdPersonUnavailable``).

Files: MP4 (H.264, yuv420p) through imageio's ffmpeg plugin (the ``imageio-ffmpeg`` wheel ships the ffmpeg
binary), GIF through pillow when that plugin is missing. :class:`EpisodeVideoWriter` writes to a temporary
name and renames on success, so an interrupted or failed episode never leaves a broken video.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pushavoid_trl.envs.torchrl_env import orchard_base
from pushavoid_trl.evaluation.figures import colorize_depth, render_gaussian_obs, video_extension

__all__ = [
    "PRIMITIVES",
    "EpisodeRecorder",
    "EpisodeVideoWriter",
    "FrameInfo",
    "ThirdPersonCamera",
    "ThirdPersonUnavailable",
    "compose_frame",
    "frame_info",
    "read_video",
    "save_still",
    "video_extension",
    "warn_once",
]

PRIMITIVES = ("+x", "-x", "+y", "-y", "+z", "-z", "open", "close")  # docs/interfaces.md, action index order
PHASE_NAMES = ("observation", "approach", "grasping", "placing")  # envs.orchard.task.PHASES (not imported: MuJoCo)
PANEL_H = 240  # the third-person view's height; depth and map are scaled (nearest) to fit it
TEXT_H = 80
GAP = 4
BLOCK = 16  # H.264 wants sizes divisible by 16 (imageio would otherwise resize and warn)
DEPTH_MAX = 2.0  # m, fixed colour scale of the depth panel (per-frame scaling would flicker)
FONT = cv2.FONT_HERSHEY_SIMPLEX


class ThirdPersonUnavailable(UserWarning):
    """The third-person RGB view cannot be rendered (no OpenGL); the video has the other panels only."""


@dataclass(frozen=True)
class FrameInfo:
    """What the overlay prints for one step. ``mask`` is the shield's mask the step was chosen under (True =
    feasible; None: no shield, or a disabled one, as for the unshielded baselines), ``primitive`` the executed
    index, ``phase`` the task phase the step was taken in, ``reward`` the step's reward."""

    method: str
    scenario: str
    step: int
    phase: str | None = None
    primitive: int | None = None
    mask: tuple[bool, ...] | None = None
    reward: float = 0.0
    overridden: bool = False


def _get(td, key, default=None):
    return td.get(key, default) if td is not None else default


def frame_info(td, nxt, *, method: str, scenario: str, step: int) -> FrameInfo:
    """The overlay of one transition ``td -> nxt`` of the pipeline env (``td["next"]`` is ``nxt``).

    The mask is ``action_mask`` of the state the action was chosen in; the executed primitive is
    ``shield/action_index`` (or the env's integer ``action`` where no shield converts it); the reward is the
    step's (shield penalty included)."""
    phase = _get(td, ("task", "phase"))
    phase = None if phase is None else PHASE_NAMES[int(phase.reshape(-1)[0])]
    prim = _get(nxt, ("shield", "action_index"))
    if prim is None or int(prim.reshape(-1)[0]) < 0:
        a = _get(td, "action")
        prim = a if a is not None and not a.is_floating_point() and a.numel() == 1 else None
    prim = None if prim is None else int(prim.reshape(-1)[0])
    mask = _get(td, "action_mask")
    count = _get(td, ("shield", "recompute_count"))
    if count is not None and int(count.reshape(-1)[0]) == 0:
        mask = None  # a disabled shield computes nothing (count stays 0; an enabled one counts its reset): all-True
    mask = None if mask is None else tuple(bool(b) for b in mask.reshape(-1).tolist())
    reward = _get(nxt, "reward")
    over = _get(nxt, ("shield", "overridden"))
    return FrameInfo(method, scenario, int(step), phase, prim, mask,
                     0.0 if reward is None else float(reward.reshape(-1)[0]),
                     False if over is None else bool(over.reshape(-1)[0]))


def _put(img, text, org, scale=0.5, color=(255, 255, 255), thick=1):
    cv2.putText(img, text, org, FONT, scale, color, thick, cv2.LINE_AA)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    (w, h), _ = cv2.getTextSize(text, FONT, 0.42, 1)
    img[: h + 8, : w + 8] = (img[: h + 8, : w + 8] * 0.35).astype(np.uint8)
    _put(img, text, (4, h + 3), 0.42)
    return img


def _fit(img: np.ndarray, height: int) -> np.ndarray:
    """Integer nearest-neighbour upscale (pixels stay visible) to at most ``height``, centred in a slot."""
    s = max(1, height // img.shape[0])
    big = np.repeat(np.repeat(img, s, 0), s, 1)
    top = (height - big.shape[0]) // 2
    out = np.zeros((height, big.shape[1], 3), np.uint8)
    out[top: top + big.shape[0]] = big[:height]
    return out


def _overlay(width: int, info: FrameInfo) -> np.ndarray:
    panel = np.full((TEXT_H, width, 3), 24, np.uint8)
    phase = info.phase if info.phase is not None else "-"
    _put(panel, f"{info.method} | {info.scenario} | step {info.step} | phase {phase} | reward {info.reward:+.3f}",
         (8, 22), 0.55)
    _put(panel, "shield mask" if info.mask is not None else "shield off", (8, 58), 0.45, (200, 200, 200))
    bw, x0, y0 = 52, 100, 38
    for i, name in enumerate(PRIMITIVES):
        x = x0 + i * (bw + 4)
        if info.mask is None:
            fill = (90, 90, 90)
        else:
            fill = (40, 150, 40) if info.mask[i] else (180, 40, 40)
        cv2.rectangle(panel, (x, y0), (x + bw, y0 + 28), fill, -1)
        if info.primitive == i:
            cv2.rectangle(panel, (x - 2, y0 - 2), (x + bw + 2, y0 + 30), (255, 220, 0), 3)
        (tw, _), _ = cv2.getTextSize(name, FONT, 0.45, 1)
        _put(panel, name, (x + (bw - tw) // 2, y0 + 19), 0.45)
    x = x0 + 8 * (bw + 4) + 8
    executed = PRIMITIVES[info.primitive] if info.primitive is not None and 0 <= info.primitive < 8 else "-"
    _put(panel, f"executed {executed}", (x, y0 + 19), 0.5, (255, 220, 0))
    if info.overridden:
        _put(panel, "OVERRIDDEN", (x, y0 + 38), 0.45, (255, 90, 90))
    return panel


def compose_frame(third_person: np.ndarray | None, depth: np.ndarray, gaussian_obs: np.ndarray,
                  info: FrameInfo) -> np.ndarray:
    """One video frame (H, W, 3) uint8, H and W multiples of 16: [third-person |] depth | map, overlay below.

    ``third_person`` (h, w, 3) uint8 RGB or None (skipped), ``depth`` (H, W) in m (0 = no return),
    ``gaussian_obs`` the policy's (4, h, w) map render."""
    panels = []
    if third_person is not None:
        tp = np.asarray(third_person)
        if tp.ndim != 3 or tp.shape[-1] != 3 or tp.dtype != np.uint8:
            raise ValueError(f"third_person: expected (H, W, 3) uint8 RGB, got {tp.shape} {tp.dtype}")
        panels.append(_label(_fit(tp, PANEL_H) if tp.shape[0] != PANEL_H else tp.copy(), "third-person"))
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth: expected (H, W) metres, got shape {d.shape}")
    panels.append(_label(_fit(colorize_depth(d, DEPTH_MAX), PANEL_H), "eye-in-hand depth"))
    panels.append(_label(_fit(render_gaussian_obs(gaussian_obs), PANEL_H), "map render"))
    gap = np.full((PANEL_H, GAP, 3), 255, np.uint8)
    row = [panels[0]]
    for p in panels[1:]:
        row += [gap, p]
    top = np.concatenate(row, axis=1)
    frame = np.concatenate([top, _overlay(top.shape[1], info)], axis=0)
    h, w = frame.shape[:2]
    return np.pad(frame, ((0, -h % BLOCK), (0, -w % BLOCK), (0, 0)))


class ThirdPersonCamera:
    """The fixed third-person RGB view of a pipeline or raw orchard env, or None where it cannot be rendered.

    The first failure of the renderer (no OpenGL: dm_control raises ``RuntimeError``; a broken EGL raises
    ``ImportError``/``OSError``/``mujoco.FatalError``) turns the view off for the episode; ``reason`` says
    why, and with ``warn=True`` one :class:`ThirdPersonUnavailable` warning is issued per process."""

    _warned: set[str] = set()

    def __init__(self, env, width: int = 320, height: int = 240, warn: bool = True):
        base = orchard_base(env)
        self.base = base  # physics is looked up per frame: composer hands out a weak proxy renewed at reset
        self.task = getattr(base, "task", None)
        self.width, self.height, self.warn = int(width), int(height), warn
        self.reason: str | None = None
        if self.task is None or not hasattr(self.task, "render_overview") or not hasattr(base, "physics"):
            self.reason = f"third-person view skipped: {type(base).__name__} has no task.render_overview camera"

    @property
    def available(self) -> bool:
        return self.reason is None

    def __call__(self) -> np.ndarray | None:
        if self.reason is not None:
            return None
        try:
            import mujoco

            errors = (RuntimeError, ImportError, OSError, mujoco.FatalError)
        except ImportError:
            errors = (RuntimeError, ImportError, OSError)
        try:
            frame = np.asarray(self.task.render_overview(self.base.physics, width=self.width, height=self.height))
        except errors as e:
            self.reason = (f"third-person view skipped: RGB rendering needs OpenGL "
                           f"(MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {type(e).__name__}: {e}")
            if self.warn:
                warn_once(self.reason)
            return None
        if frame.shape != (self.height, self.width, 3):
            raise ValueError(f"render_overview returned {frame.shape}, expected ({self.height}, {self.width}, 3)")
        return frame.astype(np.uint8, copy=False)


def warn_once(reason: str) -> None:
    """One :class:`ThirdPersonUnavailable` warning per distinct reason and process."""
    if reason not in ThirdPersonCamera._warned:
        ThirdPersonCamera._warned.add(reason)
        warnings.warn(reason + "; the video keeps the depth and map panels", ThirdPersonUnavailable, stacklevel=2)


class EpisodeVideoWriter:
    """Frames -> ``path`` (``.mp4`` through ffmpeg, or ``.gif``), all of one size, written atomically.

    MP4 frames stream to ffmpeg; GIF frames are kept until :meth:`close` (pillow writes a GIF at once). The file
    appears under its name only when :meth:`close` succeeds with at least one frame; :meth:`abort` (also on
    an exception inside ``with``) removes what was written."""

    def __init__(self, path: str | Path, fps: float = 10.0):
        self.path = Path(path)
        if self.path.suffix not in (".mp4", ".gif"):
            raise ValueError(f"video path {self.path}: suffix must be .mp4 or .gif")
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.fps = float(fps)
        self.tmp = self.path.with_name(f".{self.path.stem}.part{self.path.suffix}")
        self.frames = 0
        self.shape: tuple[int, ...] | None = None
        self._writer = None
        self._gif: list[np.ndarray] = []

    def append(self, frame: np.ndarray) -> None:
        f = np.asarray(frame)
        if f.ndim != 3 or f.shape[-1] != 3 or f.dtype != np.uint8:
            raise ValueError(f"video frame: expected (H, W, 3) uint8, got {f.shape} {f.dtype}")
        if self.shape is None:
            self.shape = f.shape
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if self.path.suffix == ".mp4":
                import imageio.v2 as imageio

                self._writer = imageio.get_writer(self.tmp, format="FFMPEG", mode="I", fps=self.fps,
                                                  codec="libx264", pixelformat="yuv420p", macro_block_size=BLOCK,
                                                  ffmpeg_log_level="error")
        elif f.shape != self.shape:
            raise ValueError(f"video frame {self.frames}: shape {f.shape} differs from the first frame's {self.shape}")
        if self._writer is not None:
            self._writer.append_data(f)
        else:
            self._gif.append(f.copy())
        self.frames += 1

    def close(self) -> Path | None:
        """Finish the file; the path, or None (and no file) when no frame was appended."""
        try:
            if self.frames == 0:
                return None
            if self._writer is not None:
                self._writer.close()
                self._writer = None
            else:
                import imageio.v3 as iio

                iio.imwrite(self.tmp, np.stack(self._gif), extension=".gif", duration=1000.0 / self.fps, loop=0)
                self._gif = []
            os.replace(self.tmp, self.path)
            return self.path
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception:  # noqa: BLE001 - the file is being discarded anyway
                pass
            self._writer = None
        self._gif = []
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> EpisodeVideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class EpisodeRecorder:
    """Records one episode of the pipeline env: per step, the third-person view, depth, map render, overlay.

    ``add(td, nxt, step)`` after each ``env.step``; ``close()`` returns the video's path (None if nothing was
    recorded). ``reason`` is why the third-person view was skipped (None when it is in the video)."""

    def __init__(self, env, path: str | Path, *, method: str, scenario: str, fps: float = 10.0,
                 warn: bool = True, third_person: bool = True):
        self.method, self.scenario = method, scenario
        self.camera = ThirdPersonCamera(env, warn=warn) if third_person else None
        self.writer = EpisodeVideoWriter(path, fps)

    @property
    def reason(self) -> str | None:
        return self.camera.reason if self.camera is not None else "third-person view off"

    def add(self, td, nxt, step: int) -> None:
        info = frame_info(td, nxt, method=self.method, scenario=self.scenario, step=step)
        tp = self.camera() if self.camera is not None else None
        if self.writer.frames == 0:
            self._with_view = tp is not None
        elif self._with_view and tp is None:
            # the renderer failed mid-episode: a black panel keeps the frame size the video started with
            tp = np.zeros((self.camera.height, self.camera.width, 3), np.uint8)
        self.writer.append(compose_frame(tp, nxt["camera", "depth"].cpu().numpy(),
                                         nxt["gaussian_obs"].cpu().numpy(), info))

    def close(self) -> Path | None:
        return self.writer.close()

    def abort(self) -> None:
        self.writer.abort()


def read_video(path: str | Path) -> np.ndarray:
    """All frames of a video written here, (T, H, W, 3) uint8 (for tests and stills)."""
    path = Path(path)
    if path.suffix == ".mp4":
        import imageio.v2 as imageio

        with imageio.get_reader(path, format="FFMPEG") as r:
            return np.stack([np.asarray(f)[..., :3] for f in r])
    import imageio.v3 as iio

    return np.asarray(iio.imread(path, index=None))[..., :3]


def save_still(video: str | Path, out: str | Path, frame: int | None = None) -> Path:
    """Frame ``frame`` (default: the middle one) of ``video`` as a PNG."""
    import imageio.v3 as iio

    frames = read_video(video)
    i = len(frames) // 2 if frame is None else int(frame)
    if not -len(frames) <= i < len(frames):
        raise IndexError(f"frame={i}: {video} has {len(frames)} frames")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(out, frames[i])
    return out
