"""What a demonstration collection holds, per scenario: the ``episodes.csv`` of one or more
``recipes/collect_expert.py`` out_dirs (or the copies under ``docs/figures/demos_*_episodes.csv``), each a row of
a markdown table: attempted, harvested, harmful harvests (a severe entrapment or a rigid contact, the metric's
collision), clean harvests, mean entrapment steps an episode, and episodes with any rigid contact.

Two collections of the same episodes (the same ``seed``/``first_episode``, e.g. one camera against another) are
compared scene for scene with ``--paired``: the harvests and harmful episodes each has that the other lacks.

Run: ``.venv/bin/python benchmarks/demo_stats.py data/expert/s25/pitch30_lab320
docs/figures/demos_s17_lookahead_lab320_episodes.csv [--paired] [--out table.md]`` (instant).
"""
from __future__ import annotations

import argparse
import csv
from pathlib import Path


def read_episodes(path: Path) -> list[dict[str, str]]:
    """The rows of a collection's ``episodes.csv`` (``path`` is the out_dir or the csv itself)."""
    f = path / "episodes.csv" if path.is_dir() else path
    if not f.is_file():
        raise SystemExit(f"{path}: no episodes.csv (a recipes/collect_expert.py out_dir has one)")
    with f.open() as fh:
        rows = list(csv.DictReader(fh))
    for k in ("harvested", "scenario", "seed", "entrapment_steps", "severe_entrapment_steps", "rigid_contact_steps"):
        if rows and k not in rows[0]:
            raise SystemExit(f"{f}: no {k!r} column")
    return rows


def harvested(r: dict[str, str]) -> bool:
    return r["harvested"] == "True"


def harmful(r: dict[str, str]) -> bool:
    return int(r["severe_entrapment_steps"] or 0) > 0 or int(r["rigid_contact_steps"] or 0) > 0


def summary(rows: list[dict[str, str]]) -> dict[str, float]:
    n = len(rows)
    h = [r for r in rows if harvested(r)]
    bad = sum(harmful(r) for r in h)
    return {"attempted": n, "harvested": len(h), "harmful": bad, "clean": len(h) - bad,
            "entrapment": sum(int(r["entrapment_steps"] or 0) for r in rows) / max(n, 1),
            "rigid": sum(int(r["rigid_contact_steps"] or 0) > 0 for r in rows)}


def table(paths: list[Path]) -> str:
    lines = ["| collection | scenario | attempted | harvested | harmful / harvests | clean | entrapment steps "
             "an episode | episodes with rigid contact |", "|---|---|---|---|---|---|---|---|"]
    for p in paths:
        rows = read_episodes(p)
        scenarios = sorted({r["scenario"] for r in rows})
        for sc in scenarios + ["all"]:
            s = summary([r for r in rows if sc in ("all", r["scenario"])])
            lines.append(f"| {p} | {sc} | {s['attempted']} | {s['harvested']} | {s['harmful']}/{s['harvested']} | "
                         f"{s['clean']} | {s['entrapment']:.2f} | {s['rigid']} |")
    return "\n".join(lines)


def paired(a: Path, b: Path) -> str:
    """Scene for scene (the same ``seed``): clean harvests only one of the two has."""
    ra = {r["seed"]: r for r in read_episodes(a)}
    rb = {r["seed"]: r for r in read_episodes(b)}
    both = sorted(set(ra) & set(rb), key=int)
    clean = lambda r: harvested(r) and not harmful(r)  # noqa: E731
    only_a = [s for s in both if clean(ra[s]) and not clean(rb[s])]
    only_b = [s for s in both if clean(rb[s]) and not clean(ra[s])]
    def names(seeds: list[str], rows: dict) -> str:
        return ", ".join(f"{s} {rows[s]['scenario']}" for s in seeds)

    return (f"{len(both)} scenes in both; clean only in {a}: {len(only_a)} ({names(only_a, ra)}); "
            f"clean only in {b}: {len(only_b)} ({names(only_b, rb)})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+", type=Path)
    ap.add_argument("--paired", action="store_true", help="compare the first two scene for scene")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    text = table(args.paths)
    if args.paired:
        if len(args.paths) < 2:
            raise SystemExit("--paired compares two collections: pass two paths")
        text += "\n\n" + paired(args.paths[0], args.paths[1])
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
