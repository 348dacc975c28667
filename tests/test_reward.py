"""RewardConfig: the paper's priority and the danger charge (per onset, per step, capped), checked at build."""
from __future__ import annotations

import math

import pytest

from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.envs.orchard.task import RewardConfig


def test_defaults_keep_the_paper_priority():
    r = RewardConfig()
    assert r.k_sc > r.sigma_danger > max(r.k_g, r.k_p, r.k_t, r.gamma_t)
    assert r.danger_step < r.sigma_danger <= r.danger_cap < r.k_sc  # one more phase outweighs an episode's danger


def test_danger_is_charged_per_onset_plus_per_step_and_capped():
    r = RewardConfig(sigma_danger=5.0, danger_step=0.5, danger_cap=7.0)
    assert r.danger(False, False, 0.0) == 0.0
    assert r.danger(True, False, 0.0) == 5.5  # onset
    assert r.danger(True, True, 5.5) == 0.5  # still trapped
    assert r.danger(True, True, 6.8) == pytest.approx(0.2)  # only what is left under the cap
    assert r.danger(True, False, 7.0) == 0.0  # cap reached: a new onset is free
    charged, prev = 0.0, False
    for d in [True] * 3 + [False] + [True] * 2:
        charged += r.danger(d, prev, charged)
        prev = d
    assert charged == 7.0
    assert RewardConfig(danger_cap=math.inf).danger(True, True, 1e9) == RewardConfig().danger_step


@pytest.mark.parametrize("kw, name", [
    ({"danger_step": 6.0}, "danger_step"),  # a step costs more than an onset
    ({"danger_cap": 1.0}, "danger_cap"),  # the cap forbids even one onset
    ({"danger_cap": -1.0}, "danger_cap"),
    ({"k_g": float("nan")}, "k_g"),
    ({"sigma_danger": True}, "sigma_danger"),
    ({"gamma_t": math.inf}, "gamma_t"),
    ({"k_sc": 4.0}, "k_sc"),  # breaks k_sc > sigma_danger
    ({"k_p": 5.0}, "k_p"),  # breaks sigma_danger > k_p
])
def test_bad_reward_values_fail_at_construction_naming_them(kw, name):
    with pytest.raises(ValueError, match=name):
        RewardConfig(**kw)


def test_env_refuses_a_bad_reward_mapping_naming_the_key():
    with pytest.raises(ValueError, match="danger_cap"):
        make_orchard_env("single_flexible", reward={"danger_cap": 0.5}, render_camera=False)
