"""``benchmarks/validation_table.py``: per-replicate and pooled rows count harvests, harmful harvests and clean ones
as the evaluator does, and later arms are compared with the first."""
from __future__ import annotations

import pytest

from benchmarks.validation_table import parse_arm, table
from pushavoid_trl.evaluation.metrics import EpisodeRecord
from pushavoid_trl.evaluation.runner import write_records


def _records(path, outcomes):
    """outcomes: (scenario, harvested, harmful, time_s) per trial."""
    return write_records([EpisodeRecord("bc", s, i, True, h, h, x, t, int(t * 20))
                          for i, (s, h, x, t) in enumerate(outcomes)], path)


def test_rows_count_clean_harvests_per_replicate_and_pooled_and_compare_the_arms(tmp_path):
    a0 = _records(tmp_path / "a0.csv", [("rigid", True, False, 10.0), ("hybrid", True, True, 20.0),
                                        ("hybrid", False, False, 30.0)])
    a1 = _records(tmp_path / "a1.csv", [("rigid", True, False, 12.0), ("hybrid", True, False, 14.0)])
    b = _records(tmp_path / "b.csv", [("rigid", True, True, 11.0), ("hybrid", True, True, 13.0)])
    text = table([parse_arm(f"a={a0},{a1}"), parse_arm(f"b={b}")])
    lines = text.splitlines()
    assert lines[2] == "| a | a0.csv | 2/3 | 1/2 = 50.0% | 1 | hybrid 1 (1) / rigid 1 (0) | 20.00 s |"
    assert lines[4] == "| a | pooled (2) | 4/5 | 1/4 = 25.0% | 3 | hybrid 2 (1) / rigid 2 (0) | 17.20 s |"
    assert lines[5] == "| b | b.csv | 2/2 | 2/2 = 100.0% | 0 | hybrid 1 (1) / rigid 1 (1) | 12.00 s |"
    assert "harmful share, b against a: 2/2 against 1/4, z = 1.73, p = 0.083" in text


@pytest.mark.parametrize("bad", ["no_label.csv", "a=", "a=missing.csv"])
def test_a_bad_arm_argument_is_named(bad, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match=bad.replace(".", r"\.")):
        parse_arm(bad)


def test_replicates_are_tested_for_a_spread_beyond_sampling_noise(tmp_path):
    same = [_records(tmp_path / f"s{i}.csv", [("hybrid", True, j < 2, 10.0) for j in range(10)]) for i in range(2)]
    apart = [_records(tmp_path / "d0.csv", [("hybrid", True, False, 10.0)] * 40),
             _records(tmp_path / "d1.csv", [("hybrid", True, True, 10.0)] * 40)]
    text = table([parse_arm(f"same={same[0]},{same[1]}"), parse_arm(f"apart={apart[0]},{apart[1]}")])
    assert ("replicates of same, homogeneity: harmful share 2/10, 2/10: chi2 = 0.00, dof = 1, p = 1.000; "
            "clean harvests per trial 8/10, 8/10: chi2 = 0.00, dof = 1, p = 1.000") in text
    assert "replicates of apart, homogeneity: harmful share 0/40, 40/40: chi2 = 80.00, dof = 1, p = 0.000" in text


def test_homogeneity_of_two_groups_is_the_two_proportion_test_squared():
    from pushavoid_trl.evaluation.stats import homogeneity_chisquare, two_proportion_ztest

    chi2, dof, p = homogeneity_chisquare([11, 5], [68, 65])
    z, p_z = two_proportion_ztest(11, 68, 5, 65)
    assert dof == 1 and chi2 == pytest.approx(z * z) and p == pytest.approx(p_z)
    with pytest.raises(ValueError, match="two groups"):
        homogeneity_chisquare([3], [10])
