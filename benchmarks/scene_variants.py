"""Is the cloned actors' harm concentrated in the scenes where the expert needs another plan than its rule's?

The lookahead expert rehearses its plan variants (``PushAndGraspExpert.variants``: the rule first, then other push
directions, reaches and sweeps) at an episode's first step and keeps the first good enough one. Where the rule's
own plan is good enough, every demo of such a scene shows that one plan; elsewhere the demos mix plans that differ
in the push, and an actor that cannot see why (docs/agents.md, "Session 27") may average them. If that is what
makes the clone's closes catch branches, its harm should be concentrated in the scenes whose rule plan is not
good enough.

- ``rehearse``: for each validation trial (``paired_seed(seed, scenario, trial)``, as ``recipes/evaluate.py seed=S
  trials=T`` plays them), the expert's search on the bare env (no camera, no shield: the rehearsals a flexible
  scene gets through the pipeline too; beside a rigid branch the pipeline's expert forecasts its shield, which
  this does not) from the scene's first state, without running the episode: one JSON line per trial with the
  kept variant's index and the rule plan's rehearsed outcome.
- ``table``: joins those lines with evaluation records (``records*.csv`` of any number of actors on the same
  trials) and compares the actors' harmful share of harvests in the scenes whose rule plan was good enough
  against the others, per scenario (pooled two-proportion z-test, and a Mann-Whitney U test on the per-scene
  shares, since an actor's trials of one scene are not independent of another actor's), and across scenarios
  with a Cochran-Mantel-Haenszel test.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/scene_variants.py rehearse --seed 1 --out variants_s1.jsonl``,
then ``table --variants variants_s1.jsonl --records docs/figures/records_validation_bc_*.csv``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.evaluation.runner import SCENARIOS, paired_seed, read_records
from pushavoid_trl.evaluation.seeding import seed_pipeline
from pushavoid_trl.modules.expert import ExpertConfig, PushAndGraspExpert

def rehearse(seed: int, trials: int, scenarios: list[str], out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w") as f:
        for scenario in scenarios:
            env = make_orchard_env(scenario, seed=0, render_camera=False)
            try:
                for t in range(trials):
                    trial_seed = paired_seed(seed, scenario, t)
                    seed_pipeline(env, trial_seed)
                    td = env.reset()
                    expert = PushAndGraspExpert(env, config=ExpertConfig())
                    t0 = time.perf_counter()
                    with torch.no_grad():
                        expert(td)  # the first step plans: the lookahead's search (choose_variant)
                    variants = [dict(v) for v in expert.variants()]
                    kept = expert.plan_info["variant"]
                    rule = expert.rehearsals[0]
                    row = dict(scenario=scenario, trial=t, seed=trial_seed, kept=variants.index(kept),
                               kept_variant=kept, rehearsals=len(expert.rehearsals),
                               rule_good_enough=bool(expert._good_enough(rule)),
                               rule=dict(grasped=bool(rule["grasped"]), entrapment=int(rule["entrapment"]),
                                         severe=int(rule["severe"]), rigid=int(expert._rigid_steps(rule))),
                               wall_s=round(time.perf_counter() - t0, 2))
                    f.write(json.dumps(row) + "\n")
                    f.flush()
                    print(json.dumps(row), flush=True)
            finally:
                env.close()


def table(variant_files: list[Path], record_files: list[Path]) -> None:
    import numpy as np
    from scipy.stats import mannwhitneyu
    from statsmodels.stats.contingency_tables import StratifiedTable

    from pushavoid_trl.evaluation.stats import two_proportion_ztest

    scenes = {}
    for p in variant_files:
        for line in p.read_text().splitlines():
            r = json.loads(line)
            scenes[(r["scenario"], int(r["seed"]))] = r
    harm: dict[tuple, list[int]] = {k: [0, 0] for k in scenes}  # harmful harvests, harvests
    used = 0
    for p in record_files:
        rows = [r for r in read_records(p) if (r.scenario, r.seed) in scenes]
        used += bool(rows)
        for r in rows:
            if r.harvested:
                harm[(r.scenario, r.seed)][1] += 1
                harm[(r.scenario, r.seed)][0] += r.harmful_collision
    if not used:
        sys.exit("no record file holds any of the rehearsed trials")
    print(f"{len(scenes)} scenes, {used} record files\n")
    print("| scenario | rule plan | scenes | harvests | harmful | share | mean per-scene share |")
    print("|---|---|---|---|---|---|---|")
    strata = []
    for scenario in SCENARIOS:
        groups = {}
        for good in (True, False):
            keys = [k for k, r in scenes.items() if r["rule_good_enough"] == good and k[0] == scenario]
            x, n = sum(harm[k][0] for k in keys), sum(harm[k][1] for k in keys)
            shares = [harm[k][0] / harm[k][1] for k in keys if harm[k][1]]
            groups[good] = (x, n, shares)
            if keys:
                print(f"| {scenario} | {'good enough' if good else 'not good enough'} | {len(keys)} | {n} | {x} | "
                      f"{x / n if n else float('nan'):.1%} | {sum(shares) / len(shares) if shares else float('nan'):.1%} |")
        (xa, na, sa), (xb, nb, sb) = groups[True], groups[False]
        if na and nb and sa and sb:
            z_p = two_proportion_ztest(xa, na, xb, nb)[1]
            u_p = mannwhitneyu(sa, sb, alternative="two-sided").pvalue
            print(f"| {scenario} | p (z-test, pooled / Mann-Whitney, per scene) | | | | {z_p:.3f} | {u_p:.3f} |")
            strata.append([[xb, nb - xb], [xa, na - xa]])
    if len(strata) > 1:
        # the scenarios differ in both harm and how often the rule's plan is good enough, so pooling them would
        # confound the two: a Cochran-Mantel-Haenszel test within scenarios instead
        st = StratifiedTable([np.array(t, dtype=float) for t in strata])
        print(f"\nwithin scenarios (Cochran-Mantel-Haenszel, {len(strata)} strata): odds ratio of harm, rule plan "
              f"not good enough against good enough, {st.oddsratio_pooled:.2f}, p = {st.test_null_odds().pvalue:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("rehearse")
    r.add_argument("--seed", type=int, default=1)
    r.add_argument("--trials", type=int, default=20, help="per scenario")
    r.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    r.add_argument("--out", type=Path, required=True)
    t = sub.add_parser("table")
    t.add_argument("--variants", type=Path, nargs="+", required=True)
    t.add_argument("--records", type=Path, nargs="+", required=True)
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.cmd == "rehearse":
        if a.trials < 1:
            sys.exit(f"--trials must be >= 1, got {a.trials}")
        rehearse(a.seed, a.trials, a.scenarios, a.out)
    else:
        table(a.variants, a.records)


if __name__ == "__main__":
    main()
