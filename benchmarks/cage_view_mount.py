"""Which eye-in-hand camera mount would see into the finger cage? For candidate mounts (the camera's height above
the approach axis, and a pitch down), the share of the cage (the task's entrapment detector, a cylinder between the
fingers) that lies in the camera's field of view, and the share of it that the gripper's own geoms do not hide.

The shipped mount (13 cm above the axis, no pitch) sees none of it (``tests/test_camera_cage_view.py``), so the
425-d state cannot tell a caught branch from a clear cage (docs/agents.md, "Session 23" and "Session 24"). This
measures the geometry that a new mount would have to get right, before any demos or actors are made for it.
The last column says whether the fruit's centre stays in view at that pose (the observation pose,
0.38 m before the fruit), which a pitched camera can lose. It is measured on the open gripper at an episode's first
state, with the camera's own intrinsics
(``EyeInHandCamera._rays_mj``) and MuJoCo's ``mj_ray`` against the camera's geom groups. A ray that first hits a
branch or the fruit counts as seen (a branch there would be the thing seen). Only the robot's own geoms hide a
point.

Run: ``.venv/bin/python benchmarks/cage_view_mount.py [--samples 4000] [--out table.md]`` (seconds).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import mujoco
import numpy as np

from pushavoid_trl.envs import make_orchard_env

SHIPPED_HEIGHT = 0.13  # m above the approach axis (assets/arm.xml, camera_mount)
HEIGHTS = (0.16, 0.13, 0.10, 0.08, 0.06)
PITCHES_DEG = (0.0, 20.0, 30.0, 40.0)


def cage_samples(env, n: int, seed: int) -> np.ndarray:
    """``n`` points drawn uniformly in the entrapment detector's cylinder, in world coordinates (n, 3)."""
    g = env.physics.bind(env.task.gripper.detector)
    radius, half = float(g.size[0]), float(g.size[1])
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.random(n))
    a = rng.random(n) * 2.0 * math.pi
    local = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-half, half, n)], axis=1)
    return np.asarray(g.xpos) + local @ np.asarray(g.xmat).reshape(3, 3).T


def _pitch_down(deg: float) -> np.ndarray:
    """Rotation about the camera's x axis that turns its view (along -z) down by ``deg`` (towards -y)."""
    c, s = math.cos(math.radians(-deg)), math.sin(math.radians(-deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def visibility(env, height: float, pitch_deg: float, points: np.ndarray) -> tuple[float, float, bool]:
    """(share of ``points`` in the field of view, share in view and not hidden by the robot, whether the fruit's
    centre is in view) for the camera moved ``SHIPPED_HEIGHT - height`` down the wrist's up axis (up, for a negative
    difference) and pitched down by ``pitch_deg``."""
    physics, task = env.physics, env.task
    cam = physics.bind(task.camera.camera)
    up = np.asarray(physics.bind(task.arm.camera_mount).xmat).reshape(3, 3)[:, 2]
    pos = np.asarray(cam.xpos) - (SHIPPED_HEIGHT - height) * up
    R = np.asarray(cam.xmat).reshape(3, 3) @ _pitch_down(pitch_deg)
    rays = task.camera._rays_mj  # unit z-depth, camera frame
    tx, ty = float(np.abs(rays[:, 0]).max()), float(np.abs(rays[:, 1]).max())
    fruit = np.asarray(physics.bind(task.fruit.body).xpos)
    local = (np.vstack([points, fruit]) - pos) @ R  # camera frame: x right, y up, looking along -z
    depth = -local[:, 2]
    in_view = (depth > 1e-6) & (np.abs(local[:, 0]) <= tx * depth) & (np.abs(local[:, 1]) <= ty * depth)
    fruit_in_view, in_view = bool(in_view[-1]), in_view[:-1]
    model, data = physics.model.ptr, physics.data.ptr
    robot = task._robot_mask
    geomid = np.zeros(1, np.int32)
    seen = 0
    for p in points[in_view]:
        vec = p - pos  # mj_ray's distance is in units of vec: a hit below 1 lies before the point
        dist = mujoco.mj_ray(model, data, pos, vec, task.camera._geomgroup, 1, -1, geomid)
        seen += not (0.0 <= dist < 1.0 and robot[geomid[0]])
    n = len(points)
    return float(in_view.sum()) / n, seen / n, fruit_in_view


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    env = make_orchard_env("multi_flexible", seed=args.seed)
    env.reset()
    base = env._env
    points = cage_samples(base, args.samples, args.seed)
    lines = ["| camera height above the approach axis | pitch down | cage in the field of view | cage seen (not hidden "
             "by the gripper) | fruit in view at the observation pose |", "|---|---|---|---|---|"]
    for height in HEIGHTS:
        for pitch in PITCHES_DEG:
            in_view, seen, fruit = visibility(base, height, pitch, points)
            mark = " (shipped)" if height == SHIPPED_HEIGHT and pitch == 0.0 else ""
            lines.append(f"| {height * 100:.0f} cm{mark} | {pitch:.0f} deg | {100 * in_view:.1f}% | {100 * seen:.1f}% "
                         f"| {'yes' if fruit else 'no'} |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    env.close()


if __name__ == "__main__":
    main()
