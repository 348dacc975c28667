"""Action shield cost: mask time per step with and without the cache, and the fraction of steps recomputed.

Scene: the toy point robot (pushavoid_trl.testing) in a map of realistic size (default 4,000 valid Gaussians of
which 300 rigid, in a 1 m cube, plus padding), driven by an expert-like policy: it prefers the primitive that heads
straight to the next waypoint of a closed loop (obstacle centres are kept 6.5 cm off its axis,
so it is mostly a straight line with rigid Gaussians in the tested neighbourhood), with a seeded 10 % of random preference vectors. The shield's own time (its ``_reset``/``_step``: cache
check, local selection, look-ahead, geometry) is measured inside the transform; the toy env's step is printed
for reference only (it is not the orchard env: the env-step ratio is for the orchard env).

    MUJOCO_GL=egl PYTHONPATH=. python benchmarks/shield.py [--steps 300] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torchrl.envs import TransformedEnv

from pushavoid_trl.testing import PointRobotCapsules, PointRobotGaussianEnv, PointRobotPredictor
from pushavoid_trl.transforms.shield import ActionShield


class TimedShield(ActionShield):
    """ActionShield that accumulates the wall time of its forward passes."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.elapsed, self.calls = 0.0, 0

    def _step(self, tensordict, next_tensordict):
        t0 = time.perf_counter()
        out = super()._step(tensordict, next_tensordict)
        self.elapsed += time.perf_counter() - t0
        self.calls += 1
        return out


class ExpertLike:
    """Heads for the current waypoint along its largest remaining axis (a closed loop of 0.4-0.8 m legs), with a
    seeded ``eps`` share of random preference vectors."""

    def __init__(self, seed: int, eps: float = 0.1) -> None:
        self.waypoints = WAYPOINTS
        self.eps, self.i = eps, 0
        self.gen = torch.Generator().manual_seed(seed)

    def __call__(self, td):
        d = self.waypoints[self.i] - td["robot", "ee_pos"]
        if float(d.norm()) < 0.015:
            self.i = (self.i + 1) % len(self.waypoints)
            d = self.waypoints[self.i] - td["robot", "ee_pos"]
        pref = torch.stack([d[..., 0], -d[..., 0], d[..., 1], -d[..., 1], d[..., 2], -d[..., 2]], -1)
        pref = torch.cat([pref / pref.abs().amax(-1, keepdim=True).clamp_min(1e-9), -torch.ones(*d.shape[:-1], 2)], -1)
        if float(torch.rand((), generator=self.gen)) < self.eps:
            pref = torch.rand(pref.shape, generator=self.gen) * 2 - 1
        td["action"] = pref
        return td


WAYPOINTS = torch.tensor([[0.4, 0.0, 0.0], [0.4, 0.4, 0.0], [-0.4, 0.4, 0.0], [-0.4, -0.4, 0.0], [0.4, -0.4, 0.0]])


def near_path(x: torch.Tensor, clear: float = 0.065) -> torch.Tensor:
    """Keeps obstacle centres ``clear`` m off the loop's axis, so the expert's line is mostly straight, while
    rigid Gaussians still crowd the local neighbourhood the shield tests."""
    start = torch.zeros(1, 3)
    a = torch.cat([start, WAYPOINTS]).to(x.dtype)  # the first leg from the start, then the loop
    b = torch.cat([WAYPOINTS[:1], WAYPOINTS.roll(-1, 0)]).to(x.dtype)
    ab = b - a
    t = (((x[:, None] - a) * ab).sum(-1) / (ab * ab).sum(-1)).clamp(0, 1)
    d = (x[:, None] - (a + t[..., None] * ab)).norm(dim=-1).amin(-1)
    return d < clear


def make(args, **shield_kw) -> TransformedEnv:
    env = PointRobotGaussianEnv(
        num_rigid=args.rigid, num_flexible=args.flexible, num_background=args.background,
        num_padding=args.padding, box=0.5, clearance=0.05, map_seed=args.seed, exclude=near_path,
    )
    shield = TimedShield(
        PointRobotPredictor(), PointRobotCapsules(0.02),
        ee_pos_key=("robot", "ee_pos"), ee_quat_key=("robot", "ee_quat"), phase_key=("task", "phase"),
        local_radius=args.local_radius, max_obstacles=args.max_obstacles, **shield_kw,
    )
    return TransformedEnv(env, shield)


def run(env: TransformedEnv, args) -> dict[str, float]:
    """Median over ``args.repeats`` identical seeded rollouts (the machine is shared: single runs are noisy)."""
    sh = env.transform
    shield_ms, rollout_ms = [], []
    for _ in range(args.repeats):
        env.set_seed(args.seed)
        policy = ExpertLike(args.seed)
        sh.elapsed, sh.calls = 0.0, 0
        t0 = time.perf_counter()
        r = env.rollout(args.steps, policy, break_when_any_done=False)
        rollout_ms.append(1e3 * (time.perf_counter() - t0) / args.steps)
        shield_ms.append(1e3 * sh.elapsed / max(sh.calls, 1))
    return {
        "shield_ms": statistics.median(shield_ms),
        "rollout_ms": statistics.median(rollout_ms),
        "recomputed": float(r["next", "shield", "recomputed"].float().mean()),
        "overridden": float(r["next", "shield", "overridden"].float().mean()),
        "all_masked": float(r["next", "shield", "all_masked"].float().mean()),
        "rigid_contacts": int(r["next", "info", "rigid_contact"].sum()),
        "n_local_max": int(r["next", "shield", "n_local"].max()),
        "path_m": float((r["next", "robot", "ee_pos"] - r["robot", "ee_pos"]).norm(dim=-1).sum()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--rigid", type=int, default=300)
    p.add_argument("--flexible", type=int, default=700)
    p.add_argument("--background", type=int, default=3000)
    p.add_argument("--padding", type=int, default=1000)
    p.add_argument("--local-radius", type=float, default=0.15)
    p.add_argument("--max-obstacles", type=int, default=256)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--inflation", choices=["additive", "outer"], default="additive")
    p.add_argument("--no-orchard", action="store_true", help="skip the orchard env part")
    p.add_argument("--scenario", default="hybrid")
    p.add_argument("--orchard-steps", type=int, default=200)
    args = p.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    n = args.rigid + args.flexible + args.background
    print(f"map: {n} valid Gaussians ({args.rigid} rigid) + {args.padding} padding slots; "
          f"K = {args.max_obstacles} local obstacles within {args.local_radius} m; H = 3; threads = {args.threads}")

    inf = dict(inflation=args.inflation)
    res = {
        "cache, margin 0.02": run(make(args, cache=True, **inf), args),
        "cache, margin 0": run(make(args, cache=True, cache_margin=0.0, **inf), args),
        "no cache": run(make(args, cache=False, **inf), args),
        "shield off": run(make(args, enabled=False), args),
    }
    hdr = f"{'variant':24s} {'shield ms/step':>14s} {'rollout ms/step':>15s} {'recomputed':>10s} " \
          f"{'overridden':>10s} {'all-masked':>10s} {'rigid hits':>10s} {'max n_local':>11s} {'path m':>10s}"
    print(hdr)
    for name, v in res.items():
        print(f"{name:24s} {v['shield_ms']:14.3f} {v['rollout_ms']:15.3f} {v['recomputed']:10.3f} "
              f"{v['overridden']:10.3f} {v['all_masked']:10.3f} {v['rigid_contacts']:10d} {v['n_local_max']:11d} "
              f"{v['path_m']:10.3f}")
    env = make(args, cache=False)
    td = env.reset()
    for adaptive in (True, False):
        env.transform.adaptive_slots = adaptive
        for batch in (1, 8):
            tdb = td.expand(batch).clone() if batch > 1 else td
            times = []
            for _ in range(30):
                t0 = time.perf_counter()
                env.transform.compute_mask(tdb)
                times.append(time.perf_counter() - t0)
            slots = "adaptive slots" if adaptive else f"all {args.max_obstacles} slots"
            print(f"one mask computation, {slots}, batch of {batch} env(s): "
                  f"{1e3 * statistics.median(times):.3f} ms (median of 30)")
    nc, off = res["no cache"], res["shield off"]
    for name in ("cache, margin 0.02", "cache, margin 0"):
        c = res[name]
        print(f"{name}: mask speed-up {nc['shield_ms'] / max(c['shield_ms'], 1e-9):.2f}x over no cache "
              f"({c['recomputed']:.1%} of steps recomputed)")
    toy_env_ms = off["rollout_ms"]
    print(f"toy env rollout step without shield: {toy_env_ms:.3f} ms (reference only: the ratio below is on "
          f"the orchard env)")
    if not args.no_orchard:
        orchard(args)


class FruitSeeker:
    """Orchard expert-like policy: prefers the primitive heading to the fruit, seeded 10 % random preferences."""

    def __init__(self, seed: int, eps: float = 0.1) -> None:
        self.gen, self.eps = torch.Generator().manual_seed(seed), eps

    def __call__(self, td):
        d = td["info", "fruit_pos"] - td["arm", "ee_pos"]
        pref = torch.stack([d[0], -d[0], d[1], -d[1], d[2], -d[2]])
        pref = torch.cat([pref / pref.abs().max().clamp_min(1e-9), -torch.ones(2)])
        if float(torch.rand((), generator=self.gen)) < self.eps:
            pref = torch.rand(8, generator=self.gen) * 2 - 1
        td["action"] = pref
        return td


def orchard(args) -> None:
    """The same figures on the orchard env (camera on), with the ground-truth Gaussian map, and the ratio."""
    try:
        from pushavoid_trl.envs import make_orchard_env
        from pushavoid_trl.testing.orchard_gt_map import GroundTruthGaussianMap
        from pushavoid_trl.transforms.orchard_shield import make_orchard_shield
    except ImportError as e:  # the orchard env is another stage of the project
        print(f"orchard env not available ({e}): ratio to the env step not measured")
        return
    from torchrl.envs import Compose

    shield = make_orchard_shield(cls=TimedShield)
    env = TransformedEnv(make_orchard_env(args.scenario, seed=args.seed), Compose(GroundTruthGaussianMap(), shield))
    rows = {}
    for name, kw in (("cache", dict(enabled=True, cache=True)), ("no cache", dict(enabled=True, cache=False)),
                     ("shield off", dict(enabled=False, cache=True))):
        for attr, val in kw.items():
            setattr(shield, attr, val)
        ms, env_ms = [], []
        for _ in range(args.repeats):
            env.set_seed(args.seed)
            shield.elapsed, shield.calls = 0.0, 0
            t0 = time.perf_counter()
            r = env.rollout(args.orchard_steps, FruitSeeker(args.seed), break_when_any_done=False)
            env_ms.append(1e3 * (time.perf_counter() - t0) / r.shape[0])
            ms.append(1e3 * shield.elapsed / max(shield.calls, 1))
        rows[name] = (statistics.median(ms), statistics.median(env_ms), r)
    base = rows["shield off"][1] - rows["shield off"][0]
    print(f"orchard '{args.scenario}', camera on, ground-truth map ({int(r['gaussians', 'valid'][0].sum())} "
          f"Gaussians), {args.orchard_steps} steps, FruitSeeker policy")
    print(f"{'variant':12s} {'shield ms/step':>14s} {'env+shield ms/step':>18s} {'recomputed':>10s} "
          f"{'rigid hits':>10s} {'shield / env step':>17s}")
    for name, (ms, env_ms, r) in rows.items():
        rec = float(r["next", "shield", "recomputed"].float().mean())
        hits = int(r["next", "info", "rigid_contact"].sum())
        print(f"{name:12s} {ms:14.3f} {env_ms:18.3f} {rec:10.3f} {hits:10d} {ms / base:17.1%}")
    print(f"env step without the shield's time: {base:.3f} ms; the issue's goal is an amortised shield cost "
          f"under 20% of it")


if __name__ == "__main__":
    main()
