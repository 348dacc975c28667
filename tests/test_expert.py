"""The push-and-grasp expert: success floor, fewer entrapments than the straight-in pilot, both action forms,
rare rigid contact, and the paper's geometric construction (key points, XOZ normal, guide point).

Episodes run without camera rendering (``render_camera=False``: the fruit counts as localized at once), which
changes nothing the expert or the pilot reads and keeps the file within its time budget; the benchmark
``benchmarks/expert_success.py`` measures the same with the camera on.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from pushavoid_trl.envs import make_orchard_env, orchard_base
from pushavoid_trl.envs.orchard.task import BIN_POS
from pushavoid_trl.kinematics import CLOSE, OPEN
from pushavoid_trl.modules.expert import (
    MOTION_SCALE, PLACE_HEIGHTS, BatchedExpert, ExpertConfig, PushAndGraspExpert, approach_frame,
    finger_push_direction, graded_preference, preference_vector,
)
from pushavoid_trl.modules.pilot import ScriptedPilot

SEEDS = range(10)


def _episode(env, policy, seed, check=None):
    env.set_seed(seed)
    td = env.reset()
    out = {"steps": 0, "entrapment": 0, "rigid": 0}
    with torch.no_grad():
        while True:
            td = policy(td)
            if check is not None:
                check(td)
            td = env.step(td)
            nxt = td["next"]
            out["steps"] += 1
            out["entrapment"] += int(nxt["info", "entrapment"])
            out["rigid"] += int(nxt["info", "rigid_contact"])
            if bool(nxt["done"]):
                break
            td = nxt
    out["harvested"] = bool(nxt["info", "harvested"])
    out["terminated"] = bool(nxt["terminated"])
    return out


def _check_both_forms(td):
    index = td["action"]
    pref = td["expert_action"]
    assert index.dtype == torch.int64 and index.shape == ()
    assert pref.shape == (8,) and pref.dtype == torch.float32
    # a ranking, not +1/-1: the choice alone at +1, every other entry in [-1, 0.8]
    assert int((pref == 1).sum()) == 1 and int(pref.argmax()) == int(index)
    assert (pref[torch.arange(8) != index] <= MOTION_SCALE + 1e-6).all() and (pref >= -1).all()


@pytest.fixture(scope="module")
def single_flexible():
    env = make_orchard_env("single_flexible", seed=0, render_camera=False)
    # the rule: what these tests are about (the lookahead's rehearsals cost ~40 s here; tests/test_expert_lookahead.py)
    expert = PushAndGraspExpert(env, config=ExpertConfig(lookahead=False))
    pilot = ScriptedPilot()
    res = {"expert": [_episode(env, expert, s, check=_check_both_forms if s == 0 else None) for s in SEEDS],
           "pilot": [_episode(env, pilot, s) for s in SEEDS]}
    env.close()
    return res


def test_expert_harvests_at_least_80_percent_of_single_flexible(single_flexible):
    ok = [r["harvested"] for r in single_flexible["expert"]]
    assert sum(ok) >= 8, ok
    assert all(r["terminated"] for r in single_flexible["expert"] if r["harvested"])


def test_expert_traps_branches_less_than_the_straight_in_pilot(single_flexible):
    e = sum(r["entrapment"] for r in single_flexible["expert"])
    p = sum(r["entrapment"] for r in single_flexible["pilot"])
    # measured (session 11, the push along the facing finger): expert 22 entrapment steps over seeds 0-9, pilot 421
    assert e < 0.1 * p, (e, p)


def test_preference_vector_argmax_is_the_index():
    idx = torch.arange(8)
    pref = preference_vector(idx)
    assert torch.equal(pref.argmax(-1), idx)
    assert torch.equal((pref == 1).sum(-1), torch.ones(8, dtype=torch.long))
    assert set(pref.unique().tolist()) == {-1.0, 1.0}


def test_graded_preference_ranks_primitives_by_progress_towards_the_target():
    err = np.array([0.05, -0.02, 0.0])  # target mostly along +x, a little along -y
    pref = graded_preference(0, err)
    assert int(pref.argmax()) == 0 and float(pref[0]) == 1.0
    # masked +x, the next-best is -y (3), then the moves that do not help, then the ones that go backwards
    order = torch.argsort(pref[1:6], descending=True) + 1
    assert int(order[0]) == 3
    assert float(pref[4]) == pytest.approx(float(pref[5]))  # up and down: equally useless
    assert float(pref[3]) > float(pref[4]) > float(pref[2]) > float(pref[1])
    assert float(pref[OPEN]) == float(pref[CLOSE]) == -1.0  # unchosen gripper commands do not advance a motion
    # a gripper command: +1 there, every other primitive -1 (the shield breaks that tie by margin)
    g = graded_preference(CLOSE, None)
    assert float(g[CLOSE]) == 1.0 and set(g[torch.arange(8) != CLOSE].tolist()) == {-1.0}


def test_keys_are_configurable_and_must_differ():
    env = make_orchard_env("single_flexible", seed=0, render_camera=False)
    try:
        ex = PushAndGraspExpert(env, action_key="expert_index", pref_key="action")
        td = ex(env.reset())
        assert td["action"].shape == (8,) and int(td["action"].argmax()) == int(td["expert_index"])
        with pytest.raises(ValueError, match="must differ"):
            PushAndGraspExpert(env, action_key="action", pref_key="action")
    finally:
        env.close()


@pytest.mark.parametrize("scenario, max_contact_steps, max_episodes", [("rigid", 0, 0), ("hybrid", 8, 3)])
def test_rigid_contact_stays_rare(scenario, max_contact_steps, max_episodes):
    """Measured on seeds 0-4, all five harvested: rigid 0 contact steps; hybrid 7 steps in three episodes (4, 1, 2:
    the open top finger grazes the rigid branch while the gripper presses on into the fruit, past the planned
    grasp point), against the pilot's hundreds (it pushes the palm into the branch)."""
    env = make_orchard_env(scenario, seed=0, render_camera=False)
    expert = PushAndGraspExpert(env, config=ExpertConfig(lookahead=False))  # the rule (lookahead: test_expert_lookahead)
    rows = [_episode(env, expert, s) for s in range(5)]
    env.close()
    contact = sum(r["rigid"] for r in rows)
    assert all(r["harvested"] for r in rows), rows
    assert contact <= max_contact_steps, rows
    assert sum(r["rigid"] > 0 for r in rows) <= max_episodes, rows


def test_guide_point_follows_the_paper_construction():
    env = make_orchard_env("multi_flexible", seed=0, render_camera=False)
    try:
        env.set_seed(1)
        td = env.reset()
        ex = PushAndGraspExpert(env, config=ExpertConfig(finger_push=False))  # the paper's push from below
        ex(td)
        fruit = td["info", "fruit_pos"].double().numpy()
        g = ex.plan_info
        assert len(g["branches"]) == 2  # the two flexible branches nearest the approach corridor
        h = np.append(fruit[:2] / np.linalg.norm(fruit[:2]), 0.0)
        z = np.array([0.0, 0.0, 1.0])
        n = g["normal"]
        lateral = np.cross(z, h)
        assert abs(n @ lateral) < 1e-9 and n @ z > 0 and abs(np.linalg.norm(n) - 1) < 1e-9  # in XOZ, upper side
        b = g["baseline"]
        b_xoz = (b @ h) * h + (b @ z) * z
        assert abs(n @ b_xoz) < 1e-9  # normal to the baseline within XOZ
        assert np.linalg.norm(g["guide"] - g["key"]) > 0.065  # beyond the gripper (palm) radius
        # pre-grasp waypoint: the paper's (z - 0.45, y + 0.4) scaled by 1/3: 0.15 m back, 0.133 m below
        pre = g["pregrasp"] - fruit
        assert abs(pre @ h + 0.15) < 1e-6 and abs(pre @ z + 0.4 / 3) < 1e-6
        # the default push along a finger keeps the 0.15 m back and passes finger_push_pass on the branch's far side
        default = PushAndGraspExpert(env)
        default(td)
        d = default.plan_info
        assert d["push_angle_deg"] != pytest.approx(90.0)  # this scene's branches are inclined
        pre = d["pregrasp"] - fruit
        assert np.allclose(pre, -0.15 * h - ExpertConfig().finger_push_pass * d["push"], atol=1e-6)
    finally:
        env.close()


def test_expert_refuses_batched_input():
    env = make_orchard_env("single_flexible", seed=0, render_camera=False)
    try:
        td = env.reset().expand(2).clone()
        with pytest.raises(ValueError, match="one env"):
            PushAndGraspExpert(env, config=ExpertConfig())(td)
        # the batched expert needs the batched pipeline, and names the factory that builds one
        with pytest.raises(ValueError, match="num_envs"):
            BatchedExpert(env)
    finally:
        env.close()


@pytest.mark.parametrize("scenario, seeds", [("rigid", (1, 3, 7, 8)), ("hybrid", (0, 2, 3, 4))])
def test_expert_plans_a_detour_that_clears_the_rigid_branch(scenario, seeds):
    """Scenes whose best detour cleared the rigid branch by less than the old 1 cm margin with grasp heights up to
    +-2 cm (through the full pipeline such plans failed against the shield, docs/learning_signal.md): the +-3 cm
    grasp heights buy each about 1 cm more (the shield's own capsule model, retreat included)."""
    env = make_orchard_env(scenario, seed=0, render_camera=False)
    try:
        # the rule's first plans (lookahead would rehearse variants and may keep another)
        narrow = PushAndGraspExpert(env, config=ExpertConfig(grasp_heights=(0.0, -0.01, 0.01, -0.02, 0.02),
                                                             lookahead=False))
        expert = PushAndGraspExpert(env, config=ExpertConfig(lookahead=False))
        for s in seeds:
            env.set_seed(s)
            td = env.reset()
            narrow(td.clone())
            expert(td)
            assert narrow.plan_info["clearance"] < 0.01, (s, narrow.plan_info)
            assert expert.plan_info["clearance"] >= max(narrow.plan_info["clearance"] + 0.009, 0.009), (s, expert.plan_info)
            assert abs(expert.plan_info["candidate"]["e_final"]) <= 0.03 + 1e-9
    finally:
        env.close()


def test_stage_follows_the_plan_then_grasps_then_places():
    env = make_orchard_env("single_flexible", seed=0, render_camera=False)
    expert = PushAndGraspExpert(env)
    seen = []

    def record(td):
        if not seen or seen[-1] != expert.stage:
            seen.append(expert.stage)

    out = _episode(env, expert, 0, check=record)
    env.close()
    assert out["harvested"]
    planned = [label for _, _, label in expert.waypoints]
    assert seen == [s for i, s in enumerate(planned) if i == 0 or planned[i - 1] != s] + ["grasp", "place"], seen


def _branch(angle_deg: float, lat: np.ndarray, z: np.ndarray) -> np.ndarray:
    a = np.radians(angle_deg)
    return np.cos(a) * lat + np.sin(a) * z


def test_finger_push_leaves_each_branch_on_the_crest_of_the_finger_nearest_its_normal():
    fruit = np.array([0.8, 0.1, 1.2])
    h, lat, z = approach_frame(fruit)
    # a level branch: its normal points up, at the top finger (90 deg): push up, as the paper's push from below
    u, angle = finger_push_direction(_branch(0.0, lat, z)[None], fruit)
    assert angle == pytest.approx(90.0) and np.allclose(u, z)
    # a branch at 120 deg in the cross-section: normal 210 deg, the lower-left finger; a tilt along the approach
    # changes nothing (the common normal of the axis and the branch lies in the cross-section)
    u, angle = finger_push_direction((_branch(120.0, lat, z) + 0.7 * h)[None], fruit)
    assert angle == pytest.approx(210.0)
    assert np.allclose(u, np.cos(np.radians(210.0)) * lat + np.sin(np.radians(210.0)) * z)
    # two branches, normals at 90 and 330 deg: one push between them reaches both crests
    _, angle = finger_push_direction(np.stack([_branch(0.0, lat, z), _branch(-120.0, lat, z)]), fruit)
    assert angle == pytest.approx(30.0)


def test_finger_push_falls_back_to_the_push_from_below_between_fingers():
    fruit = np.array([0.8, 0.1, 1.2])
    h, lat, z = approach_frame(fruit)
    # an upright branch: its normals (0 and 180 deg) lie 30 deg from a finger and 30 deg from a valley
    assert finger_push_direction(_branch(90.0, lat, z)[None], fruit, max_misalignment_deg=20.0) is None
    assert finger_push_direction(_branch(90.0, lat, z)[None], fruit, max_misalignment_deg=30.0) is not None
    # along the approach: no cross-section direction
    assert finger_push_direction(h[None], fruit) is None


def _place_plan(expert, record):
    def check(td):
        if expert.stage == "place" and expert._place is not None and "plan" not in record:
            record["plan"] = [p.copy() for p in expert._place]
            record["h"] = expert._h.copy()
            record["tcp"] = td["arm", "ee_pos"].double().numpy().reshape(3)
    return check


def test_direct_place_backs_out_then_releases_inside_the_bin_sooner_than_the_reverse_place():
    env = make_orchard_env("single_flexible", seed=0, render_camera=False)
    out = {}
    try:
        for place in ("reverse", "direct"):
            expert = PushAndGraspExpert(env, config=ExpertConfig(lookahead=False, place=place))
            record = {}
            out[place] = (_episode(env, expert, 0, check=_place_plan(expert, record)), record)
        half = orchard_base(env).task.bin.half
    finally:
        env.close()
    (rev, _), (direct, plan) = out["reverse"], out["direct"]
    assert rev["harvested"] and direct["harvested"]
    assert direct["steps"] < rev["steps"], (direct["steps"], rev["steps"])
    clear, release = plan["plan"]
    back = float(np.dot(plan["tcp"] - clear, plan["h"]))
    assert back >= ExpertConfig().place_back - 1e-9, back  # out of the canopy's front first
    rel = release - BIN_POS
    assert (np.abs(rel[:2]) <= half[:2] - ExpertConfig().place_margin + 1e-9).all() and PLACE_HEIGHTS[0] <= rel[2] <= PLACE_HEIGHTS[1]


@pytest.mark.parametrize("field,value", [("place", "teleport"), ("place_back", -0.1), ("place_back", float("nan")),
                                         ("place_margin", "4 cm")])
def test_a_bad_place_option_is_refused_naming_it(field, value):
    with pytest.raises(ValueError, match=field):
        ExpertConfig(**{field: value})
