"""Milliseconds per frame: Gaussian map update and splat render vs MuJoCo's own depth +
segmentation render of the same frame (64x40 camera, default map capacity), as ratios.

Two map states: the steady map of the test scene (a fruit, three branches), and a stress map whose
16,384 slots are all valid and inside the view. Not a test; prints figures only.
Run: MUJOCO_GL=egl PYTHONPATH=. python benchmarks/perception.py
"""
from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import torch  # noqa: E402

from pushavoid_trl.gaussians import GaussianMapConfig, RenderConfig  # noqa: E402
from pushavoid_trl.perception.segmenter import SegmenterNoise, SimSegmenter  # noqa: E402
from pushavoid_trl.transforms import GaussianMap, GaussianRender, SemanticProbabilities  # noqa: E402
from tests.mujoco_scene import Scene  # noqa: E402


def timeit(fn, reps: int, blocks: int = 5) -> float:
    """Best block mean (ms): the machine is shared, so the minimum is the least disturbed figure."""
    for _ in range(3):
        fn()
    best = float("inf")
    for _ in range(blocks):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        best = min(best, (time.perf_counter() - t0) / reps * 1e3)
    return best


def fill_map(gm: GaussianMap, td, n: int, seed: int = 0) -> None:
    """Fill every slot with a valid Gaussian on the camera's rays at depth 0.3-1.2 m."""
    g = torch.Generator().manual_seed(seed)
    pose, K = td["camera", "pose"], td["camera", "intrinsics"]
    H, W = td["camera", "depth"].shape
    u = torch.rand(n, generator=g) * W
    v = torch.rand(n, generator=g) * H
    z = 0.3 + 0.9 * torch.rand(n, generator=g)
    pc = torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    m = gm.map
    m["mean"] = (pc @ pose[:3, :3].T + pose[:3, 3]).float()
    m["cov"] = torch.eye(3).mul(0.004**2).expand(n, 3, 3).clone()
    m["sem"] = torch.nn.functional.one_hot(torch.randint(1, 4, (n,), generator=g), 4).float()
    m["opacity"] = torch.ones(n)
    m["hits"] = torch.ones(n, dtype=torch.int64)
    m["last_seen"] = torch.ones(n, dtype=torch.int64)
    m["valid"] = torch.ones(n, dtype=torch.bool)


def main() -> None:
    torch.set_num_threads(1)
    reps = int(os.environ.get("BENCH_REPS", "50"))
    scene = Scene(height=40, width=64)
    cfg = GaussianMapConfig()
    seg = SemanticProbabilities(SimSegmenter(scene.geom_classes, SegmenterNoise()))
    gm = GaussianMap(cfg)
    gr = GaussianRender(RenderConfig())
    base = scene.tensordict()
    seg(base)
    gm(base.clone())

    t_mj = timeit(scene.render, reps)
    raw = scene.tensordict()
    t_seg = timeit(lambda: seg(raw.clone()), reps)
    print(f"torch threads: {torch.get_num_threads()}, camera 64x40, capacity {cfg.capacity}, "
          f"K={cfg.max_new_per_frame}, render {RenderConfig().work_hw} -> {RenderConfig().out_hw}")
    print(f"MuJoCo depth + segmentation render: {t_mj:7.3f} ms/frame")
    print(f"SemanticProbabilities (noisy):      {t_seg:7.3f} ms/frame  ({t_seg / t_mj:5.2f}x MuJoCo)")
    for label, prefill in (("steady scene map", False), ("full map (16384 valid)", True)):
        gm.reset_map()
        gm(base.clone())
        if prefill:
            fill_map(gm, base, cfg.capacity)
        state = gm.map.clone()
        nvalid = int(state["valid"].sum())

        def upd():
            gm.map = state  # update_map never mutates its input map: no clone needed here
            gm(base.clone())

        td = base.clone()
        gm.map = state.clone()
        gm(td)
        t_up = timeit(upd, reps)
        t_re = timeit(lambda: gr(td), reps)
        tot = t_up + t_re
        print(f"[{label}, {nvalid} valid] map update {t_up:7.3f} ms ({t_up / t_mj:5.2f}x), "
              f"render {t_re:7.3f} ms ({t_re / t_mj:5.2f}x), update+render {tot:7.3f} ms = "
              f"{tot / t_mj:5.2f}x MuJoCo render")
    scene.close()


if __name__ == "__main__":
    main()
