"""Validation trials of cloned actors, side by side: one markdown row per ``records.csv`` and one pooled row per arm.

Each argument is ``LABEL=records.csv[,records.csv...]``: an arm of the comparison (a demo set, a recipe) with one
file per replicate (a training seed, a run). A row gives harvests, harmful collisions among them, clean harvests
(harvested with no harmful collision), each scenario's harvests (harmful ones in brackets) and the mean time, all
as ``pushavoid_trl.evaluation.metrics.aggregate`` counts them for the evaluator's tables. With two arms or more,
the pooled harmful share of each later arm is compared with the first's by a two-proportion z-test
(``evaluation.stats.two_proportion_ztest``, the evaluator's own). For an arm with two replicates or more, a
chi-square test of homogeneity (``evaluation.stats.homogeneity_chisquare``) says whether its replicates differ in
harmful share, and in clean harvests per trial, by more than sampling noise.

Run: ``.venv/bin/python benchmarks/validation_table.py
lab320=docs/figures/records_validation_bc_lab320_seed0_s26.csv,docs/figures/records_validation_bc_lab320_seed1_s26.csv
random300_lab320=docs/figures/records_validation_bc_random300_lab320_seed0_s26.csv``
"""
from __future__ import annotations

import argparse
from pathlib import Path

from pushavoid_trl.evaluation.metrics import EpisodeRecord, aggregate, group_records
from pushavoid_trl.evaluation.runner import read_records
from pushavoid_trl.evaluation.stats import homogeneity_chisquare, two_proportion_ztest

HEADER = ("| arm | records | harvests | harmful / harvests | clean | per scenario: harvests (harmful) | time |\n"
          "|---|---|---|---|---|---|---|")


def parse_arm(text: str) -> tuple[str, list[Path]]:
    """``LABEL=a.csv,b.csv`` as (label, paths), or an error naming the argument."""
    label, sep, files = text.partition("=")
    paths = [Path(p) for p in files.split(",") if p]
    if not sep or not label or not paths:
        raise SystemExit(f"{text!r}: expected LABEL=records.csv[,records.csv...]")
    for p in paths:
        if not p.is_file():
            raise SystemExit(f"{text!r}: {str(p)!r} is not a file")
    return label, paths


def row(label: str, name: str, records: list[EpisodeRecord]) -> str:
    c = aggregate(records)
    clean = c.n_harvested - c.n_harmful
    share = f"{c.n_harmful}/{c.n_harvested} = {100 * c.n_harmful / c.n_harvested:.1f}%" if c.n_harvested else "0/0"
    per_scenario = {s: aggregate(rs) for (s,), rs in group_records(records, by=("scenario",)).items()}
    scenarios = " / ".join(f"{s} {k.n_harvested} ({k.n_harmful})" for s, k in sorted(per_scenario.items()))
    time = sum(c.times) / len(c.times) if c.times else float("nan")
    return (f"| {label} | {name} | {c.n_harvested}/{c.n_localized} | {share} | {clean} | {scenarios} | "
            f"{time:.2f} s |")


def replicate_spread(label: str, per_file: list[list[EpisodeRecord]]) -> str:
    """One line: the chi-square homogeneity tests across an arm's replicates (harmful / harvests, clean / trials)."""
    counts = [aggregate(recs) for recs in per_file]
    parts = []
    for what, ks, ns in (("harmful share", [c.n_harmful for c in counts], [c.n_harvested for c in counts]),
                         ("clean harvests per trial", [c.n_harvested - c.n_harmful for c in counts],
                          [c.n_localized for c in counts])):
        if all(n > 0 for n in ns):
            chi2, dof, p = homogeneity_chisquare(ks, ns)
            parts.append(f"{what} {', '.join(f'{k}/{n}' for k, n in zip(ks, ns))}: chi2 = {chi2:.2f}, "
                         f"dof = {dof}, p = {p:.3f}")
    return f"replicates of {label}, homogeneity: " + "; ".join(parts)


def table(arms: list[tuple[str, list[Path]]]) -> str:
    lines, pooled, spread = [HEADER], [], []
    for label, paths in arms:
        per_file = [read_records(p) for p in paths]
        lines += [row(label, p.name, recs) for p, recs in zip(paths, per_file)]
        everything = [r for recs in per_file for r in recs]
        if len(paths) > 1:
            lines.append(row(label, f"pooled ({len(paths)})", everything))
            spread.append(replicate_spread(label, per_file))
        pooled.append((label, aggregate(everything)))
    (first, a), tests = pooled[0], list(spread)
    for label, b in pooled[1:]:
        if a.n_harvested and b.n_harvested:
            z, p = two_proportion_ztest(b.n_harmful, b.n_harvested, a.n_harmful, a.n_harvested)
            tests.append(f"harmful share, {label} against {first}: {b.n_harmful}/{b.n_harvested} against "
                         f"{a.n_harmful}/{a.n_harvested}, z = {z:.2f}, p = {p:.3f}")
    return "\n".join(lines + ([""] + tests if tests else [])) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("arms", nargs="+", help="LABEL=records.csv[,records.csv...]")
    ap.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = ap.parse_args()
    text = table([parse_arm(a) for a in args.arms])
    print(text, end="")
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
