"""The ladder in one table: expert through the full pipeline, BC alone, then the agents, on the same paired trials.

    python recipes/evaluate.py methods=[expert,bc,ae_td3,td3,dqn] reference=ae_td3 trials=5 workers=2 \\
        video=false run_dir=runs/ladder
    python benchmarks/ladder.py runs/ladder/records.csv [more records.csv ...] --trials 5 > docs/figures/ladder.md

Every records.csv must come from ``recipes/evaluate.py`` with the same ``seed`` (trial i of a scenario then has
the same scene for every method, ``runner.paired_seed``); ``--trials N`` keeps trials 0..N-1 of each, so a
20-trial ``make run`` and a 5-trial ladder run pool on their 5 shared trials. ``--seed 3 4`` pools the trials of
several seeds' runs (a ladder on held-out seeds: ``docs/figures/ladder_fresh_s36.md``). A (method, scenario, seed)
found in two files must agree, or the script stops, naming it.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pushavoid_trl.evaluation.metrics import EpisodeRecord  # noqa: E402
from pushavoid_trl.evaluation.runner import SCENARIOS, paired_seed, read_records  # noqa: E402
from pushavoid_trl.evaluation.tables import display_table, pooled_table, to_markdown  # noqa: E402

RUNGS = ("expert", "bc", "ae_td3", "td3", "dqn", "ddpg", "sac", "rrt_connect")


def pool(files: list[Path], trials: int, seed: int | list[int]) -> list[EpisodeRecord]:
    """The records of trials 0..trials-1 of every lab scenario, for each of ``seed`` (one seed or several)."""
    seeds = [seed] if isinstance(seed, int) else list(seed)
    keep = {(s, paired_seed(k, s, i)) for k in seeds for s in SCENARIOS for i in range(trials)}
    out: dict[tuple, EpisodeRecord] = {}
    for f in files:
        for r in read_records(f):
            if (r.scenario, r.seed) not in keep:
                continue
            key = (r.method, r.scenario, r.seed)
            if key in out and out[key] != r:
                raise SystemExit(f"{f}: {key} differs from an earlier file ({out[key]} vs {r})")
            out[key] = r
    if not out:
        raise SystemExit(f"no records of trials 0..{trials - 1} (seed={seeds}) in {[str(f) for f in files]}")
    return list(out.values())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("records", nargs="+", type=Path)
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--seed", type=int, nargs="+", default=[0], help="the evaluate runs' seed(s)")
    ap.add_argument("--reference", default="ae_td3")
    a = ap.parse_args()
    recs = pool(a.records, a.trials, a.seed)
    methods = [m for m in RUNGS if any(r.method == m for r in recs)]
    methods += sorted({r.method for r in recs} - set(methods))
    df = pooled_table(recs, methods, reference=a.reference if a.reference in methods else methods[0])
    n = {m: sum(r.method == m for r in recs) for m in methods}
    seeds = " and ".join(map(str, a.seed))
    print(f"Ladder: {a.trials} paired trials x {len(SCENARIOS)} lab scenarios x seed {seeds} per method "
          f"({', '.join(f'{m} n={k}' for m, k in n.items())}); collision = rigid contact or severe entrapment, of "
          "harvests; time in simulated seconds.\n")
    print(to_markdown(display_table(df, ["method"], pooled=True)))


if __name__ == "__main__":
    main()
