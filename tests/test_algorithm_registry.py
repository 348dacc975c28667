"""One registry says which algorithms exist and which run shielded; the recipes' YAMLs, the policy loader and
the evaluator all read it, and an unknown name is named."""
from __future__ import annotations

from pathlib import Path

import pytest

from pushavoid_trl.algorithms import ALGORITHMS, LEARNED, get_algorithm, shielded
from tests.toy_env import compose

ROOT = Path(__file__).resolve().parents[1]


def test_the_registry_holds_the_five_methods_and_bc_and_only_ae_td3_and_bc_are_shielded():
    assert set(LEARNED) == {"ae_td3", "td3", "ddpg", "sac", "dqn", "bc"}
    assert [n for n in LEARNED if shielded(n)] == ["ae_td3", "bc"]
    assert [n for n in LEARNED if not get_algorithm(n).online] == ["bc"]
    assert {n: a.action_space for n, a in ALGORITHMS.items()}["dqn"] == "discrete"
    with pytest.raises(ValueError, match="ppo.*ae_td3"):
        get_algorithm("ppo")


@pytest.mark.parametrize("algo", sorted(LEARNED))
def test_algo_yaml_takes_shield_and_action_space_from_the_registry(algo: str):
    cfg = compose([f"algo={algo}"])
    assert cfg.algo.shield is get_algorithm(algo).shielded
    assert cfg.algo.action_space == get_algorithm(algo).action_space
    assert compose([f"algo={algo}", "algo.shield=true"]).algo.shield is True  # still overridable


def test_every_algo_yaml_is_registered_and_every_registered_algo_has_a_yaml():
    assert {p.stem for p in (ROOT / "recipes" / "conf" / "algo").glob("*.yaml")} == set(LEARNED)


def test_loader_and_evaluator_read_the_registry():
    import pushavoid_trl.modules
    from pushavoid_trl.evaluation import methods as policy
    from pushavoid_trl.evaluation import runner
    from pushavoid_trl.modules import policy as old_path

    assert pushavoid_trl.modules.load_policy is old_path.load_policy is policy.load_policy  # re-exports
    assert runner.LEARNED == policy.LEARNED == LEARNED
    assert set(LEARNED) < set(runner.METHODS)
    for name, algo in ALGORITHMS.items():
        assert policy.METHOD_ENV[name] == {"shield": algo.shielded, "action": algo.env_action}


def test_recipe_utils_stays_small():
    """issue 12: the per-algorithm switches left recipes/utils.py for the registry."""
    assert len((ROOT / "recipes" / "utils.py").read_text().splitlines()) <= 300
