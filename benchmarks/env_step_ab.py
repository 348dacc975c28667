"""The working tree's env step against a base commit's, both in one process, in interleaved rounds.

On a shared 2-core KVM machine the load swings by more than a few percent between runs (and within one: a run of
``env_step.py`` saw round ratios from 1.5x to 4.1x), so two separate runs cannot show a cut of a few percent.
Here the base commit's package is extracted with ``git archive`` and imported under another name
(``pushavoid_base``; its own imports rewritten), and the two step the same scenario and seeds in alternating
rounds, with raw physics (``mj_step`` x 25 from the working tree's envs' states) timed in each round too. Reported:
per env-step medians over the rounds, the median of the per-round ratios new / base, and each side's ratio to raw
physics.

Run: ``.venv/bin/python benchmarks/env_step_ab.py --base aa8a131 [--rounds 12] [--full-rounds 8]``
"""
from __future__ import annotations

import argparse
import importlib
import pathlib
import statistics
import subprocess
import sys
import tempfile

import torch

from env_step import RawPhysics, Stepper, cpu_name  # benchmarks/ is the script's folder, so on sys.path

REPO = pathlib.Path(__file__).resolve().parents[1]


def import_base(commit: str, into: pathlib.Path):
    """The package at ``commit`` as the module ``pushavoid_base``."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", commit, "pushavoid_trl"], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    pkg = into / "pushavoid_base"
    (into / "pushavoid_trl").rename(pkg)
    for f in pkg.rglob("*.py"):
        f.write_text(f.read_text().replace("pushavoid_trl", "pushavoid_base"))
    sys.path.insert(0, str(into))
    return importlib.import_module("pushavoid_base")


def compare(make_new, make_old, rounds: int, steps: int) -> dict[str, list[float]]:
    st = {"base": Stepper(make_old()), "new": Stepper(make_new())}
    for s in st.values():
        s(3)
    new_env = st["new"].env
    raw = RawPhysics(getattr(new_env, "base_env", new_env).envs)
    out: dict[str, list[float]] = {"base": [], "new": [], "raw": []}
    for r in range(rounds):
        out["raw"].append(raw(30))
        for k in (("base", "new") if r % 2 == 0 else ("new", "base")):
            out[k].append(st[k](steps))
    for s in st.values():
        s.env.close()
    return out


def report(label: str, t: dict[str, list[float]]) -> None:
    med = {k: statistics.median(v) for k, v in t.items()}
    ratios = [n / b for n, b in zip(t["new"], t["base"])]
    print(f"{label}: base {1e3 * med['base']:.3f} ms, new {1e3 * med['new']:.3f} ms per env-step; new / base per "
          f"round: median {statistics.median(ratios):.3f} ({min(ratios):.3f}-{max(ratios):.3f}); to raw physics "
          f"({1e3 * med['raw']:.3f} ms): base {med['base'] / med['raw']:.2f}x, new {med['new'] / med['raw']:.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", required=True, help="the commit to compare the working tree with")
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=12, help="rounds of the base env without camera")
    ap.add_argument("--full-rounds", type=int, default=8, help="rounds of the full pipeline (0: skip)")
    ap.add_argument("--scenario", default="random")
    args = ap.parse_args()
    torch.set_num_threads(1)
    import pushavoid_trl
    from pushavoid_trl.envs.torchrl_env import make_batched_orchard_env

    with tempfile.TemporaryDirectory() as tmp:
        base = import_base(args.base, pathlib.Path(tmp))
        base_batched = importlib.import_module("pushavoid_base.envs.torchrl_env").make_batched_orchard_env
        n, scen = args.num_envs, args.scenario
        print(f"CPU: {cpu_name()}; torch threads 1; scenario {scen}; num_envs {n}; base {args.base}")
        report(f"base env without camera, {n} envs batched",
               compare(lambda: make_batched_orchard_env(n, scen, seed=0, render_camera=False),
                       lambda: base_batched(n, scen, seed=0, render_camera=False), args.rounds, 30))
        if args.full_rounds:
            report(f"full pipeline, {n} envs batched",
                   compare(lambda: pushavoid_trl.make_env(scen, seed=0, num_envs=n),
                           lambda: base.make_env(scen, seed=0, num_envs=n), args.full_rounds, 10))


if __name__ == "__main__":
    main()
