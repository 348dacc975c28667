"""``benchmarks/cage_sensor_demos.py``: per stored episode, the steps with a branch in the cage and the 'close'
commands given with one there, split by the episode's harmful collision."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from pushavoid_trl.kinematics import CLOSE
from tests.test_agents_demo_mix import _demo_folder

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import cage_sensor_demos  # noqa: E402


def test_counts_the_sensor_on_steps_and_the_closes_given_with_a_branch_in_the_cage(tmp_path):
    sensor = torch.zeros(40, 1)
    sensor[[3, 4, 5, 13]] = 1.0  # episode 0: three steps with a branch in the cage, episode 1: one
    index = torch.zeros(40, dtype=torch.long)
    index[[5, 9, 13, 30]] = CLOSE  # episode 0 closes once on the branch and once clear, episode 1 on it
    folder = _demo_folder(tmp_path / "demos", extra={"cage_sensor": sensor, "expert_index": index})
    rows = {r["harmful"]: r for r in cage_sensor_demos.rows(folder)[:2]}  # episode 0 clean, 1 severe
    assert rows[False] == {"family": "single_flexible", "harmful": False, "steps": 10, "sensor_on": 3, "closes": 2,
                           "closes_sensor_on": 1}
    assert rows[True] == {"family": "single_flexible", "harmful": True, "steps": 10, "sensor_on": 1, "closes": 1,
                          "closes_sensor_on": 1}
    with pytest.raises(SystemExit, match="cage_sensor"):
        cage_sensor_demos.rows(_demo_folder(tmp_path / "blind"))
