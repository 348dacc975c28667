"""benchmarks/ladder.py pools evaluation runs on their shared paired trials and refuses records that disagree."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from pushavoid_trl.evaluation.metrics import EpisodeRecord
from pushavoid_trl.evaluation.runner import paired_seed, write_records

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("ladder", ROOT / "benchmarks" / "ladder.py")
ladder = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ladder)


def _rec(method: str, trial: int, harvested: bool = True) -> EpisodeRecord:
    return EpisodeRecord(method, "rigid", paired_seed(0, "rigid", trial), True, harvested, harvested, False,
                         8.0 if harvested else 30.0, 160 if harvested else 600)


def test_pools_the_shared_trials_of_two_runs_and_drops_later_trials(tmp_path):
    a = write_records([_rec("ae_td3", i) for i in range(20)], tmp_path / "a.csv")  # a 20-trial make run
    b = write_records([_rec("bc", i, harvested=i % 2 == 0) for i in range(5)] + [_rec("ae_td3", 0)], tmp_path / "b.csv")
    recs = ladder.pool([a, b], trials=5, seed=0)
    assert sorted((r.method, r.seed) for r in recs) == sorted(
        [("ae_td3", paired_seed(0, "rigid", i)) for i in range(5)] + [("bc", paired_seed(0, "rigid", i)) for i in range(5)])


def test_refuses_two_files_that_disagree_on_one_trial(tmp_path):
    a = write_records([_rec("bc", 0)], tmp_path / "a.csv")
    b = write_records([_rec("bc", 0, harvested=False)], tmp_path / "b.csv")
    with pytest.raises(SystemExit, match="bc"):
        ladder.pool([a, b], trials=1, seed=0)


def test_pools_the_trials_of_several_seeds_and_only_those(tmp_path):
    def rec(seed: int, trial: int) -> EpisodeRecord:
        return EpisodeRecord("bc", "rigid", paired_seed(seed, "rigid", trial), True, True, True, False, 8.0, 160)

    a = write_records([rec(3, i) for i in range(4)] + [rec(4, i) for i in range(4)] + [rec(0, 0)], tmp_path / "a.csv")
    recs = ladder.pool([a], trials=2, seed=[3, 4])
    assert sorted(r.seed for r in recs) == sorted(paired_seed(k, "rigid", i) for k in (3, 4) for i in range(2))
