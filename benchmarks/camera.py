"""Ray-cast camera (mj_multiRay) against the EGL renderer: depth error, geom-id agreement and time per frame.

Needs a GL backend for the reference image: ``MUJOCO_GL=egl .venv/bin/python benchmarks/camera.py [--steps 30]``.

``--floor`` (no GL): what one ``mj_multiRay`` frame costs against what it casts at, on ``random`` seed 11: the
camera as built, then with every geom but the spheres (the cheapest primitive to intersect) left out of the cast
groups. Near-equal times mean the frame's cost is MuJoCo's per-ray overhead, not the scene.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from pushavoid_trl.envs import make_orchard_env


def ray_floor(reps: int) -> None:
    """Time the ray-cast frame with the scene's geoms, then with the spheres only (geom groups edited in place)."""
    import mujoco

    env = make_orchard_env("random", seed=11)
    env.reset()
    cam, m = env.task.camera, env.physics.model
    n_rays = cam.width * cam.height

    def per_frame() -> float:
        cam.raycast(env.physics)
        t0 = time.perf_counter()
        for _ in range(reps):
            cam.raycast(env.physics)
        return (time.perf_counter() - t0) / reps

    full = per_frame()
    groups = m.geom_group.copy()
    spheres = m.geom_type == int(mujoco.mjtGeom.mjGEOM_SPHERE)
    m.geom_group[~spheres] = 5  # outside the camera's groups 0-2
    only = per_frame()
    m.geom_group[:] = groups
    print(f"| {m.ngeom} geoms | {1e3 * full:.2f} ms a frame ({1e6 * full / n_rays:.2f} us a ray) |")
    print(f"| the {int(spheres.sum())} spheres only | {1e3 * only:.2f} ms a frame ({1e6 * only / n_rays:.2f} us a ray) |")
    env.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--floor", action="store_true", help="time the ray cast against the geoms it casts at (no GL)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from env_step import cpu_name  # benchmarks/ is the script's folder, so on sys.path

    print(f"CPU: {cpu_name()}")
    if args.floor:
        ray_floor(args.reps)
        return
    print("| scenario, seed | depth error median / p95 | same geom id | ray-cast | EGL depth + seg |")
    print("|---|---|---|---|---|")
    for scen, seed in (("hybrid", 3), ("random", 11), ("rigid", 0)):
        env = make_orchard_env(scen, seed=seed)
        cam = env.task.camera
        g = torch.Generator().manual_seed(0)
        td = env.reset()
        errs, same = [], []
        for _ in range(args.steps):
            td["action"] = torch.randint(0, 6, (), generator=g)
            td = env.step(td)["next"]
            d_ray, id_ray = cam.raycast(env.physics)
            d_gl, id_gl = cam.render_depth(env.physics), cam.render_segmentation(env.physics)
            both = (d_ray > 0) & (d_gl > 0)
            errs.append(np.abs(d_ray - d_gl)[both])
            same.append((id_ray == id_gl).mean())
            if bool(td["done"]):
                td = env.reset()
        e = np.concatenate(errs)
        t0 = time.perf_counter()
        for _ in range(args.reps):
            cam.raycast(env.physics)
        t_ray = (time.perf_counter() - t0) / args.reps
        t0 = time.perf_counter()
        for _ in range(args.reps):
            cam.render_depth(env.physics)
            cam.render_segmentation(env.physics)
        t_gl = (time.perf_counter() - t0) / args.reps
        print(f"| {scen}, {seed} | {1e3 * np.median(e):.2f} mm / {1e3 * np.percentile(e, 95):.2f} mm | "
              f"{100 * np.mean(same):.2f} % | {1e3 * t_ray:.2f} ms | {1e3 * t_gl:.2f} ms |")
        env.close()


if __name__ == "__main__":
    main()
