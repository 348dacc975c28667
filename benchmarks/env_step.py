"""Env steps against raw physics, as ratios measured in one run, plus the per-stage profile of the full pipeline.

Reported (issue 11 targets in brackets), each against raw ``mujoco.mj_step`` x 25 substeps (one control step)
of the same compiled model, timed in rounds interleaved with the env under test so that a change in machine
load hits both alike:

- full pipeline (``pushavoid_trl.make_env``: ray-cast camera, perception, map, render, proprio, shield), per
  env-step, with ``num_envs`` envs batched in one process [<= 8x] and with one env;
- base env without camera (``make_orchard_env(render_camera=False)``), one env and ``num_envs`` batched
  [<= 2x].

Raw physics is timed from the states the batched full pipeline's envs are in at that moment (copied into a
spare ``MjData``), so both sides step the same contacts.

Run: ``.venv/bin/python benchmarks/env_step.py [--num-envs 8] [--steps 30] [--rounds 5]``
"""
from __future__ import annotations

import argparse
import cProfile
import inspect
import os
import platform
import pstats
import statistics
import subprocess
import time

import mujoco
import torch

import pushavoid_trl
from pushavoid_trl.envs.torchrl_env import make_batched_orchard_env, make_orchard_env


def cpu_name() -> str:
    """``lscpu`` model name (every figure names the CPU it ran on)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except Exception:  # noqa: BLE001 - no lscpu (macOS)
        return platform.processor() or "unknown CPU"


class Stepper:
    """Steps an env (single or batched) with seeded random actions, resetting finished episodes."""

    def __init__(self, env, seed: int = 0):
        self.env = env
        self.g = torch.Generator().manual_seed(seed)
        spec = env.full_action_spec[env.action_key]
        self.pref = spec.dtype.is_floating_point
        self.n = max(1, env.batch_size.numel())
        self.td = env.reset()

    def __call__(self, steps: int) -> float:
        """Seconds per env-step (a batched step counts num_envs env-steps)."""
        shape = tuple(self.env.batch_size)
        t0 = time.perf_counter()
        for _ in range(steps):
            if self.pref:
                self.td["action"] = torch.rand(*shape, 8, generator=self.g) * 2 - 1
            else:
                self.td["action"] = torch.randint(0, 6, shape, generator=self.g)
            _, self.td = self.env.step_and_maybe_reset(self.td)
        return (time.perf_counter() - t0) / (steps * self.n)


class RawPhysics:
    """``mj_step`` x n_sub from the very states that the given envs are in (each on its own compiled model,
    since scenes resize geoms): the floor any env step is compared to. Physics cost depends on the state
    (contacts, constraints), so a fixed resting state would understate it; only ``mj_step`` is timed."""

    def __init__(self, orchard_envs: list):
        self.envs = orchard_envs
        self.datas = [mujoco.MjData(e.physics.model.ptr) for e in orchard_envs]
        e0 = orchard_envs[0]
        self.n_sub = int(round(e0.task.control_timestep / e0.task.physics_timestep))

    def __call__(self, steps: int) -> float:
        total = 0.0
        for k in range(steps):
            j = k % len(self.envs)
            model = self.envs[j].physics.model.ptr
            mujoco.mj_copyData(self.datas[j], model, self.envs[j].physics.data.ptr)
            t0 = time.perf_counter()
            mujoco.mj_step(model, self.datas[j], nstep=self.n_sub)
            total += time.perf_counter() - t0
        return total / steps


def interleaved(envs: dict[str, Stepper], raw: RawPhysics, steps: int, rounds: int) -> dict[str, list[float]]:
    """Time per env-step of each env, and of raw physics, in each of ``rounds`` interleaved rounds."""
    per_round: dict[str, list[float]] = {k: [] for k in envs} | {"raw": []}
    for _ in range(rounds):
        per_round["raw"].append(raw(steps * 2))
        for k, st in envs.items():
            per_round[k].append(st(steps))
    return per_round


def stage_profile(stepper: Stepper, steps: int) -> list[tuple[str, float]]:
    """cProfile of ``steps`` steps: cumulative ms per env-step of each stage."""
    from pushavoid_trl.transforms import perception as P
    from pushavoid_trl.transforms import shield as S

    pr = cProfile.Profile()
    pr.enable()
    t = stepper(steps)
    pr.disable()
    stats = pstats.Stats(pr).stats
    n = steps * stepper.n

    def cum(file_suffix: str, fn: str, line: int | None = None) -> float:
        return 1e3 * sum(v[3] for k, v in stats.items()
                         if k[0].endswith(file_suffix) and k[2] == fn and (line is None or k[1] == line)) / n

    def method(cls, name: str) -> float:
        fn = getattr(cls, name)
        return cum(os.path.basename(inspect.getsourcefile(fn)), fn.__name__, inspect.getsourcelines(fn)[1])

    def builtin(name: str) -> float:
        return 1e3 * sum(v[3] for k, v in stats.items() if k[0] == "~" and name in k[2]) / n

    rows = [
        ("physics (mj_step2 + mj_step1 per substep)",
         builtin("mujoco._functions.mj_step1") + builtin("mujoco._functions.mj_step2")),
        ("composer control steps (FastSubstepEnvironment.step)", cum("orchard/environment.py", "step")),
        ("IK (pytorch-kinematics, batched)", cum("kinematics.py", "ik_step")),
        ("camera (ray-cast depth + ids)", cum("entities.py", "cache_frame")),
        ("entrapment (mj_geomDistance)", cum("task.py", "_check_entrapment")),
        ("contact scan (after_substep)", cum("task.py", "after_substep")),
        ("composer observation updater", cum("updater.py", "update")),
        ("batched env step (N control steps, IK, stacking)", cum("torchrl_env.py", "_step")),
        ("SemanticProbabilities (segmenter)", method(P.SemanticProbabilities, "_call")),
        ("GaussianMap (map update)", method(P.GaussianMap, "_call")),
        ("GaussianRender (splat render)", method(P.GaussianRender, "_call")),
        ("ProprioState (map queries)", method(P.ProprioState, "_call")),
        ("ActionShield (look-ahead mask)", method(S.ShieldMask, "_step") + method(S.MaskedArgmax, "_inv_call")
         + method(S.MaskedArgmax, "_step") + method(S.OverridePenalty, "_step")),
    ]
    rows.append(("total under the profiler", 1e3 * t))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=30, help="steps per env per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--scenario", default="random")
    ap.add_argument("--no-profile", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    n = args.num_envs
    print(f"CPU: {cpu_name()}; torch threads 1; scenario {args.scenario}; num_envs {n}")
    full_b = pushavoid_trl.make_env(args.scenario, seed=0, num_envs=n)
    full_1 = pushavoid_trl.make_env(args.scenario, seed=0)
    base_1 = make_orchard_env(args.scenario, seed=0, render_camera=False)
    base_b = make_batched_orchard_env(n, args.scenario, seed=0, render_camera=False)
    steppers = {
        f"full pipeline, {n} envs batched": Stepper(full_b),
        "full pipeline, 1 env": Stepper(full_1),
        "base env without camera, 1 env": Stepper(base_1),
        f"base env without camera, {n} envs batched": Stepper(base_b),
    }
    raw = RawPhysics(full_b.base_env.envs)  # the states the batched full pipeline visits
    interleaved(steppers, raw, 3, 1)  # warm-up
    per_round = interleaved(steppers, raw, args.steps, args.rounds)
    t = {k: statistics.fmean(v) for k, v in per_round.items()}
    print(f"raw mj_step x{raw.n_sub} (from the envs' states): {1e3 * t['raw']:.3f} ms per control step")
    for k in steppers:
        # the machine's load swings within a run (KVM neighbours): each round's own ratio shows by how much
        ratios = [e / r for e, r in zip(per_round[k], per_round["raw"])]
        print(f"{k:45s} {1e3 * t[k]:8.3f} ms per env-step ({1 / t[k]:6.1f} env-steps/s)  "
              f"ratio to raw physics {t[k] / t['raw']:5.2f}x (rounds: median {statistics.median(ratios):5.2f}x, "
              f"{min(ratios):5.2f}-{max(ratios):5.2f}x)")
    if not args.no_profile:
        print(f"per-stage profile, full pipeline, {n} envs batched (cProfile, cumulative ms per env-step):")
        print("| stage | ms per env-step |\n|---|---|")
        for label, ms in stage_profile(steppers[f"full pipeline, {n} envs batched"], args.steps):
            print(f"| {label} | {ms:.2f} |")
    for st in steppers.values():
        st.env.close()


if __name__ == "__main__":
    main()
