"""The expert's lookahead: a camera-less copy of the env replays the episode's scene and the primitives executed so
far, a rehearsal forecasts the bare episode exactly (from its first state or from mid-episode, a hand-over's), and the
expert keeps the rehearsed plan that traps least and avoids rigid contact.

The traced cases (docs/expert.md, "Session 17"): in ``multi_flexible`` seed 3 the rule pushes only the branch within
2 cm of the corridor onto its finger, and the second branch, 2.5 cm off, falls into a valley of the bundle and sits
in the open cage for 14 steps; the push onto the 330 deg finger traps nothing. In ``hybrid`` seed 1 no detour of the
rule clears the rigid branch by ``rigid_margin`` and the open finger grazes it for 4 steps; shifted 1 cm sideways,
the detour clears it. In ``random`` seed 7 the branch the fingers close on with the fruit stays out of the cage
only when pushed towards 180 deg, between two fingers' crests (a variant session 18 added).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv

from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.modules.expert import (LOOKAHEAD_VARIANTS, NEAR_FRUIT_RIGID_DISTANCE, NEAR_FRUIT_VARIANTS,
                                          ExpertConfig, PushAndGraspExpert)
from pushavoid_trl.transforms.orchard_shield import make_orchard_shield

SCENARIO, SEED = "multi_flexible", 3


def _bare_counts(config: ExpertConfig, steps: int | None = None, scenario: str = SCENARIO,
                 seed: int = SEED) -> tuple[dict, PushAndGraspExpert]:
    """The bare env's episode for ``steps`` steps (None: as many as the expert's kept rehearsal ran, known after its
    first step): entrapment, severe and rigid-contact steps."""
    env = make_orchard_env(scenario, seed=0, render_camera=False)
    expert = PushAndGraspExpert(env, config=config)
    env.set_seed(seed)
    td = env.reset()
    out = {"entrapment": 0, "severe": 0, "rigid": 0}
    n = 0
    with torch.no_grad():
        while True:
            nxt = env.step(expert(td))["next"]
            n += 1
            if steps is None:
                steps = next(r["steps"] for r in expert.rehearsals if r["variant"] == expert.plan_info["variant"])
            out["entrapment"] += int(nxt["info", "entrapment"])
            out["severe"] += int(nxt["info", "severe_entrapment"])
            out["rigid"] += int(nxt["info", "rigid_contact"])
            if bool(nxt["done"]) or n >= steps:
                return out, expert
            td = nxt


@pytest.fixture(scope="module")
def looked_ahead():
    """The lookahead expert's episode, as far as its kept rehearsal ran, and that rehearsal."""
    counts, expert = _bare_counts(ExpertConfig())  # lookahead is the default
    chosen = next(r for r in expert.rehearsals if r["variant"] == expert.plan_info["variant"])
    return counts, expert, chosen


def test_a_replayed_scene_starts_in_the_same_state():
    env = make_orchard_env(SCENARIO, seed=0, render_camera=False)
    env.set_seed(SEED)
    env.reset()
    copy = make_orchard_env(SCENARIO, seed=0, render_camera=False)._env
    copy.task.replay_scene(env._env.task.scene)
    copy.reset()
    assert copy.task.scene is env._env.task.scene
    np.testing.assert_array_equal(copy.physics.get_state(), env._env.physics.get_state())
    copy.reset()  # the replay is used once: the next episode draws its own scene
    assert copy.task.scene is not env._env.task.scene
    with pytest.raises(TypeError, match="replay_scene needs a Scene, got dict"):
        copy.task.replay_scene({})


def test_a_rehearsal_forecasts_the_bare_episode_step_for_step():
    expert = PushAndGraspExpert(make_orchard_env(SCENARIO, seed=0, render_camera=False),
                                config=ExpertConfig(lookahead=False))
    env = expert.env
    env.set_seed(SEED)
    env.reset()
    forecast = expert.rehearse({})
    actual, _ = _bare_counts(ExpertConfig(lookahead=False), steps=forecast["steps"])
    assert forecast["grasped"] and not forecast["pruned"]
    assert {k: forecast[k] for k in actual} == actual
    assert actual["entrapment"] == 14  # the traced case: the second branch in the open cage


def test_a_rehearsal_looks_no_further_than_the_episode_limit():
    env = make_orchard_env(SCENARIO, seed=0, max_steps=30, render_camera=False)
    expert = PushAndGraspExpert(env, config=ExpertConfig(lookahead=False))
    env.set_seed(SEED)
    env.reset()
    r = expert.rehearse({})
    assert r["steps"] == 30 and not r["grasped"]  # the approach alone: the grasp comes ~80 steps in


def test_lookahead_keeps_the_rehearsed_plan_that_traps_least(looked_ahead):
    counts, expert, chosen = looked_ahead
    rule = expert.rehearsals[0]
    assert rule["variant"] == {} and rule["entrapment"] == 14
    assert expert.plan_info["variant"] == {"push_angle_deg": 330.0}
    assert chosen["grasped"] and chosen["entrapment"] == 0 and chosen["severe"] == 0 and chosen["rigid"] == 0
    assert counts == {"entrapment": 0, "severe": 0, "rigid": 0}  # the episode does what its rehearsal did
    assert expert.plan_info["push_angle_deg"] == pytest.approx(330.0)


def test_lookahead_keeps_a_detour_that_does_not_graze_the_rigid_branch():
    counts, expert = _bare_counts(ExpertConfig(), scenario="hybrid", seed=1)
    rule = expert.rehearsals[0]
    assert rule["variant"] == {} and rule["grasped"] and rule["rigid"] == 4
    chosen = next(r for r in expert.rehearsals if r["variant"] == expert.plan_info["variant"])
    assert chosen["grasped"] and chosen["rigid"] == 0 and chosen["severe"] == 0
    assert counts == {k: chosen[k] for k in counts} and counts["rigid"] == 0


def test_lookahead_frees_a_branch_the_fingers_crests_close_on_with_a_push_between_them():
    # random seed 7: every variant up to session 17's closes a branch into the fingers with the fruit (the rule: 53
    # severe steps); the push towards 180 deg, between two crests, traps nothing
    counts, expert = _bare_counts(ExpertConfig(), scenario="random", seed=7)
    rule = expert.rehearsals[0]
    assert rule["variant"] == {} and rule["grasped"] and rule["severe"] == 53
    assert all(r["severe"] > 0 or r["pruned"] for r in expert.rehearsals[1:8])
    assert expert.plan_info["variant"] == {"push_angle_deg": 180.0}
    assert counts == {"entrapment": 0, "severe": 0, "rigid": 0}


@pytest.mark.parametrize("field, value, message", [
    ("push_angle_deg", float("nan"), "push_angle_deg must be a finite angle"),
    ("lookahead_steps", 0, "lookahead_steps must be a positive int"),
    ("lookahead_enough", -1, "lookahead_enough must be an int >= 0"),
    ("place_steps", -1, "place_steps must be an int >= 0"),
])
def test_bad_lookahead_settings_are_named(field, value, message):
    with pytest.raises(ValueError, match=message):
        ExpertConfig(**{field: value})



@pytest.mark.parametrize("grasp_at, counts", [(380, True), (381, False)])
def test_a_rehearsed_grasp_too_late_to_place_the_fruit_is_no_grasp(grasp_at, counts):
    # rigid scene 702 through the full pipeline (session 32): a detour the shield overrode grasped 459 steps in and
    # was kept, and the episode timed out holding the fruit. With place_steps (220) of 600 left, 380 is the latest
    env = make_orchard_env("rigid", seed=0, render_camera=False)
    expert = PushAndGraspExpert(env, config=ExpertConfig(place_steps=220))
    env.set_seed(0)
    env.reset()
    assert expert._episode_limit() == 600 and len(env.task.executed_actions) == 0
    n = [0]

    def step():
        n[0] += 1
        return (lambda key: key == "grasped" and n[0] >= grasp_at), False

    r = expert._run_rehearsal(step, {}, None)
    assert r["steps"] == grasp_at + expert.cfg.lookahead_steps - 1
    assert r["grasped"] is counts and r.get("late_grasp", False) is not counts
    assert expert._good_enough(r) is counts

def _rule_steps(env, expert, steps: int):
    """``steps`` steps of ``expert`` on ``env`` from a reset of ``SCENARIO`` seed ``SEED``; the last observation."""
    env.set_seed(SEED)
    td = env.reset()
    with torch.no_grad():
        for _ in range(steps):
            td = env.step(expert(td))["next"]
    return td


def _counts_of_next_steps(env, expert, td, steps: int) -> dict:
    """Entrapment, severe and rigid-contact steps of the next ``steps`` steps of ``expert`` from ``td``."""
    out = {"entrapment": 0, "severe": 0, "rigid": 0}
    with torch.no_grad():
        for _ in range(steps):
            td = env.step(expert(td))["next"]
            out["entrapment"] += int(td["info", "entrapment"])
            out["severe"] += int(td["info", "severe_entrapment"])
            out["rigid"] += int(td["info", "rigid_contact"])
    return out


def test_replay_history_brings_the_copy_to_the_envs_mid_episode_state():
    env = make_orchard_env(SCENARIO, seed=0, render_camera=False)
    expert = PushAndGraspExpert(env, config=ExpertConfig(lookahead=False))
    _rule_steps(env, expert, 40)
    assert len(env._env.task.executed_actions) == 40
    expert.replay_history()
    copy = expert._rehearsal()
    np.testing.assert_array_equal(copy.physics.get_state(), env._env.physics.get_state())
    assert copy.task.executed_actions == env._env.task.executed_actions and copy.task.phase == env._env.task.phase


def test_a_copy_that_does_not_reach_the_envs_state_is_an_error():
    env = make_orchard_env(SCENARIO, seed=0, render_camera=False)
    expert = PushAndGraspExpert(env, config=ExpertConfig(lookahead=False))
    _rule_steps(env, expert, 10)
    acts = env._env.task.executed_actions
    acts[3] = 4 if acts[3] != 4 else 5  # one primitive the env did not execute
    with pytest.raises(RuntimeError, match=r"replayed 10 executed primitives but does not match the env"):
        expert.replay_history()


def test_a_rehearsal_from_mid_episode_forecasts_a_fresh_plan_from_there_step_for_step():
    # a hand-over at step 40: the expert forgets its plan (start_over) and plans afresh from the state it is in; the
    # rehearsal from that state, on the copy, must be that very continuation
    env = make_orchard_env(SCENARIO, seed=0, render_camera=False)
    expert = PushAndGraspExpert(env, config=ExpertConfig(lookahead=False))
    td = _rule_steps(env, expert, 40)
    forecast = expert.rehearse({"push_angle_deg": 330.0})
    expert.start_over()
    expert.cfg = expert._base_cfg = ExpertConfig(lookahead=False, push_angle_deg=330.0)
    actual = _counts_of_next_steps(env, expert, td, forecast["steps"])
    assert forecast["grasped"] and {k: forecast[k] for k in actual} == actual


def test_rehearsing_carrying_on_forecasts_the_rest_of_the_episode_step_for_step():
    # the clone on the copy takes over the expert's plan and progress (PLAN_STATE) at step 40, and the real expert,
    # going on without a re-plan, does what the clone did
    env = make_orchard_env(SCENARIO, seed=0, render_camera=False)
    expert = PushAndGraspExpert(env, config=ExpertConfig(lookahead=False))
    td = _rule_steps(env, expert, 40)
    forecast = expert.rehearse_carrying_on()
    actual = _counts_of_next_steps(env, expert, td, forecast["steps"])
    assert forecast["grasped"] and forecast["variant"] is None
    assert {k: forecast[k] for k in actual} == actual
    assert actual["entrapment"] == 14  # the rule's traced case, as from the episode's start


def test_a_cage_replan_keeps_carrying_on_unless_a_fresh_plan_rehearses_strictly_better(monkeypatch):
    env = make_orchard_env(SCENARIO, seed=0, render_camera=False)
    expert = PushAndGraspExpert(env, config=ExpertConfig(lookahead=False))
    td = _rule_steps(env, expert, 40)
    tcp, fruit = (td[k].reshape(3).double().numpy() for k in (("arm", "ee_pos"), ("info", "fruit_pos")))

    def outcome(variant, trapped):
        return {"variant": variant, "grasped": True, "entrapment": trapped, "severe": 0, "rigid": 0, "steps": 50,
                "pruned": False}

    monkeypatch.setattr(expert, "rehearse_carrying_on", lambda worst=None: outcome(None, 5))
    monkeypatch.setattr(expert, "rehearse", lambda overrides, worst=None: outcome(overrides, 5))
    assert expert.replan_in_cage(tcp, fruit) is None  # every variant ties: carry on
    assert len(expert.cage_rehearsals) == 1 + len(expert.variants())
    better = {"finger_push": False}
    monkeypatch.setattr(expert, "rehearse", lambda overrides, worst=None: outcome(overrides, 2 if overrides == better
                                                                                 else 5))
    assert expert.replan_in_cage(tcp, fruit) == better
    assert expert.cfg.finger_push is False and expert.plan_info["cage_variant"] == better
    assert len(expert.cage_rehearsals) == 1 + 3  # the search stops at a good enough one (lookahead_enough = 3)



def test_a_sweep_nearer_the_fruit_frees_a_branch_every_far_plan_leaves_in_the_cage():
    # multi_flexible seed 15: the rule traps 9 steps and session 18's best plan as many; the sweep 4 cm nearer the fruit
    # (NEAR_FRUIT_VARIANTS, session 28) opens there and traps nothing
    env = make_orchard_env(SCENARIO, seed=0, render_camera=False)
    expert = PushAndGraspExpert(env, config=ExpertConfig(lookahead=False))
    env.set_seed(15)
    env.reset()
    rule, nearer = expert.rehearse({}), expert.rehearse(NEAR_FRUIT_VARIANTS[0])
    assert NEAR_FRUIT_VARIANTS[0] == {"lift_back": 0.055} and NEAR_FRUIT_VARIANTS[0] in expert.variants()
    assert rule["grasped"] and rule["entrapment"] == 9
    assert nearer["grasped"] and nearer["entrapment"] == 0 and nearer["severe"] == 0 and nearer["rigid"] == 0



def test_a_pushed_detour_swept_nearer_the_fruit_frees_the_hybrid_branch_every_other_plan_traps():
    # hybrid seed 0: the best of the other 21 plans traps 9 steps (session 29); the detour pushing at 330 deg with the
    # sweep 3 cm nearer the fruit (NEAR_FRUIT_VARIANTS' last, session 32, from benchmarks/plan_sweep.py) traps none
    env = make_orchard_env("hybrid", seed=0, render_camera=False)
    expert = PushAndGraspExpert(env, config=ExpertConfig(lookahead=False))
    env.set_seed(0)
    env.reset()
    plan = {"lift_back": 0.065, "push_angle_deg": 330.0, "push_detours": True}
    assert NEAR_FRUIT_VARIANTS[-1] == plan
    nearer = expert.rehearse(plan)
    assert nearer["grasped"] and nearer["entrapment"] == 0 and nearer["severe"] == 0 and nearer["rigid"] == 0
    assert expert.rehearse({})["entrapment"] > 3  # the rule, for contrast

def _fruit_contact_before_the_final_approach(config: ExpertConfig, scenario: str, seed: int) -> int:
    env = make_orchard_env(scenario, seed=0, render_camera=False)
    expert = PushAndGraspExpert(env, config=config)
    env.set_seed(seed)
    td = env.reset()
    touched = 0
    with torch.no_grad():
        for _ in range(300):
            td = env.step(expert(td))["next"]
            if expert.stage in ("grasp", "place"):
                return touched
            touched += env.task.robot_fruit_contact(env.physics)
    raise AssertionError("the expert never reached its final approach")


def test_the_nearer_sweep_presses_on_the_fruit_before_the_final_approach_and_the_rule_does_not():
    rule = _fruit_contact_before_the_final_approach(ExpertConfig(lookahead=False), SCENARIO, 15)
    nearer = _fruit_contact_before_the_final_approach(ExpertConfig(lookahead=False, lift_back=0.055), SCENARIO, 15)
    assert rule == 0 and nearer > 0


def test_near_fruit_sweeps_are_rehearsed_where_asked_except_beside_a_rigid_branch_through_an_unforecast_shield():
    env = make_orchard_env(SCENARIO, seed=0, render_camera=False)
    off = PushAndGraspExpert(env, config=ExpertConfig.from_mapping({"near_fruit_sweeps": False}))
    assert off.variants() == LOOKAHEAD_VARIANTS
    assert PushAndGraspExpert(env).variants() == LOOKAHEAD_VARIANTS + NEAR_FRUIT_VARIANTS
    hybrid = make_orchard_env("hybrid", seed=0, render_camera=False)
    hybrid.set_seed(0)
    hybrid.reset()
    bare = PushAndGraspExpert(hybrid)
    assert bare.rigid_distance_to_fruit() < NEAR_FRUIT_RIGID_DISTANCE  # hybrid's rigid branch beside the fruit
    assert bare.variants() == LOOKAHEAD_VARIANTS + NEAR_FRUIT_VARIANTS  # no shield: the rehearsal is exact
    blind = PushAndGraspExpert(TransformedEnv(hybrid, make_orchard_shield()),
                               config=ExpertConfig(shield_forecast=False))
    assert blind.shielded and blind.variants() == LOOKAHEAD_VARIANTS  # session 28: the shield blocked them there
