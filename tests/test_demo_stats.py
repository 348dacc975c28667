"""``benchmarks/demo_stats.py``: a collection's harmful harvests are those with a severe entrapment or a rigid
contact, and two collections of the same scenes are compared scene for scene."""
from __future__ import annotations

import csv

from benchmarks.demo_stats import paired, read_episodes, summary

FIELDS = ["episode", "seed", "scenario", "harvested", "steps", "entrapment_steps", "severe_entrapment_steps",
          "rigid_contact_steps"]


def _csv(path, rows):
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(FIELDS)
        w.writerows(rows)
    return path


def test_harmful_harvests_are_severe_or_rigid_and_scenes_pair_by_seed(tmp_path):
    a = _csv(tmp_path / "a.csv", [[0, 10, "rigid", True, 200, 0, 0, 0], [1, 11, "rigid", True, 210, 0, 0, 3],
                                  [2, 12, "hybrid", True, 300, 25, 5, 0], [3, 13, "hybrid", False, 600, 40, 30, 0]])
    b = _csv(tmp_path / "b.csv", [[0, 10, "rigid", False, 600, 0, 0, 0], [1, 11, "rigid", True, 205, 0, 0, 0],
                                  [2, 12, "hybrid", True, 280, 4, 0, 0], [3, 13, "hybrid", True, 290, 0, 0, 0]])
    s = summary(read_episodes(a))
    assert (s["attempted"], s["harvested"], s["harmful"], s["clean"], s["rigid"]) == (4, 3, 2, 1, 1)
    assert s["entrapment"] == 65 / 4
    text = paired(a, b)
    assert "clean only in " + str(a) + ": 1 (10 rigid)" in text
    assert "clean only in " + str(b) + ": 3 (11 rigid, 12 hybrid, 13 hybrid)" in text
