"""What recording an episode video costs per step, against the pipeline step itself.

One env of the full pipeline (shielded, a constant preference policy) steps ``--steps`` times with and without
an :class:`EpisodeRecorder`; then the recorder's parts are timed alone: the third-person render
(``render_overview``, 320 x 240 RGB through EGL), the frame composition (panels and overlay, cv2) and the MP4
encode (imageio-ffmpeg, H.264). Also: the PLY export of the final map.
Run: ``MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python benchmarks/video.py [--steps 40]``
"""
from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import torch
from torchrl.envs.utils import step_mdp

from pushavoid_trl.evaluation.video import EpisodeRecorder, ThirdPersonCamera, compose_frame, frame_info
from pushavoid_trl.gaussians import export_ply
from pushavoid_trl.gaussians.ply import valid_gaussians
from pushavoid_trl.pipeline import make_env


def _cpu() -> str:
    for line in open("/proc/cpuinfo"):
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


def run(steps: int, record: bool, out: Path):
    env = make_env("rigid", 0)
    pref = torch.full((8,), -1.0)
    pref[0] = 1.0  # +x: towards the tree
    rec = EpisodeRecorder(env, out / "bench.mp4", method="bench", scenario="rigid") if record else None
    td = env.reset()
    t0 = time.perf_counter()
    for i in range(steps):
        td = env.step(td.set("action", pref.clone()))
        if rec is not None:
            rec.add(td, td["next"], i + 1)
        nxt = td["next"]
        td = step_mdp(td)
    if rec is not None:
        rec.close()
    dt = (time.perf_counter() - t0) / steps
    return dt, env, td, nxt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=40)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        base, env, _, _ = run(args.steps, False, out)
        env.close()
        with_video, env, td, nxt = run(args.steps, True, out)
        cam = ThirdPersonCamera(env)
        cam()
        n = 20
        t = time.perf_counter()
        for _ in range(n):
            tp = cam()
        t_render = (time.perf_counter() - t) / n
        info = frame_info(td, nxt, method="bench", scenario="rigid", step=1)
        depth, g = nxt["camera", "depth"].numpy(), nxt["gaussian_obs"].numpy()
        t = time.perf_counter()
        for _ in range(n):
            frame = compose_frame(tp, depth, g, info)
        t_compose = (time.perf_counter() - t) / n
        from pushavoid_trl.evaluation.video import EpisodeVideoWriter

        w = EpisodeVideoWriter(out / "enc.mp4", 10)
        w.append(frame)  # starts ffmpeg
        t = time.perf_counter()
        for _ in range(n):
            w.append(frame)
        w.close()
        t_encode = (time.perf_counter() - t) / n
        m = valid_gaussians(nxt["gaussians"])
        t = time.perf_counter()
        export_ply(m, out / "map.ply")
        t_ply = time.perf_counter() - t
        size = (out / "map.ply").stat().st_size
        env.close()
    print(f"CPU: {_cpu()}; {args.steps} steps, rigid, full pipeline, 1 env, 1 torch thread")
    print(f"pipeline step           {base * 1e3:7.1f} ms")
    print(f"pipeline step + video   {with_video * 1e3:7.1f} ms  (+{(with_video - base) * 1e3:.1f} ms, "
          f"x{with_video / base:.2f})")
    print(f"  third-person render   {t_render * 1e3:7.1f} ms/frame (320x240 RGB)")
    print(f"  compose + overlay     {t_compose * 1e3:7.1f} ms/frame ({frame.shape[1]}x{frame.shape[0]})")
    print(f"  MP4 encode            {t_encode * 1e3:7.1f} ms/frame (same frame repeated: a lower bound)")
    print(f"PLY export              {t_ply * 1e3:7.1f} ms for {len(m)} Gaussians ({size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
