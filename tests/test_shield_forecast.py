"""The expert's forecast of the pipeline shield on its rehearsal copy (pushavoid_trl.modules.shield_forecast)."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import step_mdp

from pushavoid_trl.conventions.classes import RIGID
from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.modules.expert import NEAR_FRUIT_VARIANTS, ExpertConfig, PushAndGraspExpert
from pushavoid_trl.modules.shield_forecast import ShieldForecast
from pushavoid_trl.testing.orchard_gt_map import GroundTruthGaussianMap
from pushavoid_trl.testing.policies import FruitSeekingRandomPreferences
from pushavoid_trl.transforms.gripper_mask import GripperNoOpMask
from pushavoid_trl.transforms.orchard_shield import make_orchard_shield

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _composer_obs(td) -> dict:
    """The rehearsal copy's composer observation names for the pipeline's keys."""
    return {"arm/joint_pos": td["arm", "joint_pos"].numpy(), "arm/ee_pos": td["arm", "ee_pos"].numpy(),
            "arm/ee_quat": td["arm", "ee_quat"].numpy(), "arm/gripper/state": td["gripper", "state"].numpy(),
            "task/phase": td["task", "phase"].numpy()}


def test_forecast_executes_what_the_pipeline_shield_executes_on_a_rigid_walk():
    """The same shield in a pipeline over a ground-truth rigid map, cache off so that every mask is fresh: over a
    seeded fruit-seeking walk beside the rigid branches, the forecast picks the executed primitive on every step."""
    shield = make_orchard_shield(cache=False)
    base = make_orchard_env("rigid", seed=4, render_camera=False)
    env = TransformedEnv(base, Compose(GroundTruthGaussianMap(classes=(RIGID,)), shield))
    forecast = ShieldForecast(shield, pad=0.0)  # the pipeline's map here is the unpadded ground truth
    env.set_seed(4)
    td = env.reset()
    forecast.begin(base.physics, base.task.geom_classes)
    policy = FruitSeekingRandomPreferences(5, bias=0.7)
    agree = overridden = skipped_masking = 0
    for _ in range(80):
        td = policy(td)
        pref = td["action"].clone()
        obs = _composer_obs(td)
        predicted = forecast(obs, int(pref.argmax()), pref)
        full, _, _ = shield.compute_mask(td)
        if not forecast._near_rigid(obs["arm/ee_pos"].astype(float), float(obs["arm/joint_pos"][0])):
            skipped_masking += int((~full).sum())  # the envelope test skipped a state the shield masks in
        td = env.step(td)
        agree += predicted == int(td["next", "shield", "action_index"])
        overridden += bool(td["next", "shield", "overridden"])
        td = step_mdp(td)
    assert overridden > 0, "the shield never overrode the walk: the comparison could not fail"
    assert 0 < forecast.computed < forecast.steps == 80, "the envelope test skipped all steps or none"
    assert skipped_masking == 0
    assert agree == 80


def test_forecast_is_found_only_where_the_pipeline_has_its_shield_on():
    bare = make_orchard_env("hybrid", seed=0, render_camera=False)
    assert ShieldForecast.of(bare) is None
    assert PushAndGraspExpert(bare).forecast is None
    off = TransformedEnv(bare, make_orchard_shield(enabled=False))
    assert ShieldForecast.of(off) is None
    shielded = TransformedEnv(bare, Compose(make_orchard_shield(), GripperNoOpMask()))
    forecast = ShieldForecast.of(shielded)
    assert forecast is not None and isinstance(forecast.gripper_mask, GripperNoOpMask)
    assert PushAndGraspExpert(shielded).forecast is not None  # on by default
    unforecast = PushAndGraspExpert(shielded, config=ExpertConfig(shield_forecast=False))
    assert unforecast.forecast is None and unforecast.blind_forecast is None and unforecast.shielded


def test_forecast_rehearses_every_plan_beside_a_rigid_branch_the_near_fruit_ones_included():
    """hybrid's rigid branch lies 8-14 cm from its fruit: through the shield, the forecasting expert rehearses the
    near-fruit plans, and every other plan, through its forecast. Without a rigid branch near the fruit, nothing is
    forecast."""
    bare = make_orchard_env("hybrid", seed=4, render_camera=False)
    bare.set_seed(4)
    bare.reset()
    shielded = TransformedEnv(bare, make_orchard_shield())
    assert PushAndGraspExpert(bare).rigid_distance_to_fruit() < 0.15
    on = ExpertConfig(shield_forecast=True)
    expert = PushAndGraspExpert(shielded, config=on)
    assert expert.variants()[-len(NEAR_FRUIT_VARIANTS):] == NEAR_FRUIT_VARIANTS
    assert all(expert.forecasts(v) for v in expert.variants())
    flexible = make_orchard_env("multi_flexible", seed=4, render_camera=False)
    flexible.set_seed(4)
    flexible.reset()
    far = PushAndGraspExpert(TransformedEnv(flexible, make_orchard_shield()), config=on)
    assert far.forecast is not None and not any(far.forecasts(v) for v in far.variants())


def test_a_rigid_obstacle_only_the_perceived_map_holds_masks_the_move_into_it():
    """A flexible branch the noisy detector fused as rigid masks the pipeline's moves as a rigid one would
    (hybrid seed 15, session 29): the forecast takes the perceived map's rigid obstacles in, beside the truth."""
    from pushavoid_trl.conventions.classes import NUM_CLASSES
    from pushavoid_trl.kinematics import ArmKinematics, PRIMITIVE_DIRECTIONS

    bare = make_orchard_env("single_flexible", seed=0, render_camera=False)  # no rigid branch near the arm
    bare.set_seed(0)
    td = bare.reset()
    kin = ArmKinematics()
    q = td["arm", "joint_pos"]
    a, b, _ = kin.capsules(q, td["gripper", "state"].reshape(()))
    u = torch.stack([torch.cos(q[0]), torch.sin(q[0]), torch.zeros(())])  # the approach axis
    into = int((PRIMITIVE_DIRECTIONS[:6] @ u).argmax())  # the Cartesian primitive along it
    ahead = kin.PALM_RADIUS + 0.008 + 0.01  # clear of the palm, its pad and cache margin by 1 cm: one step hits it
    phantom = TensorDict({"mean": (b[3] + ahead * u)[None], "cov": torch.eye(3)[None] * 1e-6,
                          "sem": torch.nn.functional.one_hot(torch.tensor([RIGID]), NUM_CLASSES).float(),
                          "valid": torch.tensor([True]), "hits": torch.tensor([5]), "opacity": torch.ones(1)}, [1])
    obs = _composer_obs(td)
    pref = torch.full((8,), -1.0)
    pref[into] = 1.0
    choices = {}
    for perceived in (False, True):
        forecast = ShieldForecast(make_orchard_shield(), perceived=perceived)
        forecast.observe(td.clone().set("gaussians", phantom))
        forecast.begin(bare.physics, bare.task.geom_classes)
        choices[perceived] = forecast(obs, into, pref)
    assert choices[False] == into  # the truth has nothing there
    assert choices[True] != into


def test_a_forecast_that_sees_only_what_the_map_has_seen_masks_nothing_unseen():
    """With ``seen_only`` the forecast's truth is limited to where the perceived map holds a rigid obstacle: over
    a walk beside ``rigid``'s branches it masks as the whole truth does when the map has seen all of it, and it
    overrides nothing when the map has seen none of it (the pipeline's shield is blind there too)."""
    shield = make_orchard_shield(cache=False)
    base = make_orchard_env("rigid", seed=4, render_camera=False)
    env = TransformedEnv(base, Compose(GroundTruthGaussianMap(classes=(RIGID,)), shield))
    env.set_seed(4)
    td = env.reset()
    truth, all_seen, none_seen = (ShieldForecast(shield, pad=0.0, perceived=False),
                                  ShieldForecast(shield, pad=0.0, seen_only=True),
                                  ShieldForecast(shield, pad=0.0, seen_only=True))
    all_seen.observe(td)  # the pipeline's map is the ground truth: every rigid capsule is seen
    for forecast in (truth, all_seen, none_seen):
        forecast.begin(base.physics, base.task.geom_classes)
    policy = FruitSeekingRandomPreferences(5, bias=0.7)
    overridden = {"truth": 0, "all": 0, "none": 0}
    for _ in range(40):
        td = policy(td)
        pref = td["action"].clone()
        obs, greedy = _composer_obs(td), int(pref.argmax())
        chosen = {"truth": truth(obs, greedy, pref), "all": all_seen(obs, greedy, pref),
                  "none": none_seen(obs, greedy, pref)}
        assert chosen["all"] == chosen["truth"]
        for name, c in chosen.items():
            overridden[name] += int(c != greedy)
        td = step_mdp(env.step(td))
    assert overridden["truth"] > 0, "the walk was never masked: the comparison could not fail"
    assert overridden["none"] == 0


def test_a_forecast_search_that_never_grasps_falls_back_to_the_unforecast_search(monkeypatch):
    """Where no plan grasps through the forecast (``rigid`` seed 14, session 29, 494 of 600 steps overridden), the
    forecast cannot rank the plans: the expert searches again unforecast, without the near-fruit plans beside the
    rigid branch, as session 28's expert did, and adopts that search's best."""
    from pushavoid_trl.modules.expert import LOOKAHEAD_VARIANTS

    bare = make_orchard_env("hybrid", seed=4, render_camera=False)
    bare.set_seed(4)
    bare.reset()
    expert = PushAndGraspExpert(TransformedEnv(bare, make_orchard_shield()),
                                config=ExpertConfig(shield_forecast=True))
    forecast_plans = expert.variants()

    def rehearse(overrides, worst=None):  # through the forecast nothing grasps; unforecast, the second plan does
        out = {"variant": dict(overrides), "entrapment": 0, "severe": 0, "rigid": 0, "pruned": False}
        if expert.forecasts(overrides):
            return {**out, "grasped": False, "steps": 600, "overridden": 500}
        return {**out, "grasped": overrides == LOOKAHEAD_VARIANTS[1], "steps": 100}

    monkeypatch.setattr(expert, "rehearse", rehearse)
    assert expert.choose_variant() == LOOKAHEAD_VARIANTS[1]
    assert expert.variants() == LOOKAHEAD_VARIANTS  # unforecast beside a rigid branch: no near-fruit plan
    assert [r["variant"] for r in expert.rehearsals] == [dict(v) for v in forecast_plans + LOOKAHEAD_VARIANTS[:2]]




def test_a_forecast_grasp_that_strikes_a_rigid_branch_blind_is_not_adopted(monkeypatch):
    """A plan clean through the forecast whose blind check (the truth only where the map has seen it) strikes the
    rigid branch loses to the next plan whose check is clean (hybrid seed 1, session 29: a clean forecast, then 4
    rigid contacts). Only a plan that would become the best is checked."""
    from pushavoid_trl.modules.expert import LOOKAHEAD_VARIANTS

    bare = make_orchard_env("hybrid", seed=4, render_camera=False)
    bare.set_seed(4)
    bare.reset()
    expert = PushAndGraspExpert(TransformedEnv(bare, make_orchard_shield()),
                                config=ExpertConfig(shield_forecast=True))
    assert expert.blind_forecast is not None and expert.blind_forecast.seen_only

    def rehearse(overrides, worst=None, blind=False):  # every plan grasps cleanly; blind, the rule strikes
        assert expert.forecasts(overrides)
        rigid = 3 if blind and overrides == LOOKAHEAD_VARIANTS[0] else 0
        return {"variant": dict(overrides), "blind": blind, "grasped": True, "entrapment": 0, "severe": 0,
                "rigid": rigid, "steps": 100, "pruned": False, "overridden": 10}

    monkeypatch.setattr(expert, "rehearse", rehearse)
    assert expert.choose_variant() == LOOKAHEAD_VARIANTS[1]
    assert [(r["variant"], r["blind"]) for r in expert.rehearsals] == [
        ({}, False), ({}, True), (dict(LOOKAHEAD_VARIANTS[1]), False), (dict(LOOKAHEAD_VARIANTS[1]), True)]
    unchecked = PushAndGraspExpert(TransformedEnv(bare, make_orchard_shield()),
                                   config=ExpertConfig(shield_forecast=True, forecast_blind_check=False))
    assert unchecked.blind_forecast is None


def test_an_episode_too_short_for_a_grasp_ends_the_forecast_search_when_no_step_was_overridden(monkeypatch):
    """A forecast rehearsal that reaches the episode's end without a grasp and without one override is the bare
    rehearsal: the episode is too short for any plan, so the search stops there (and its fallback after one
    unforecast rehearsal), instead of rehearsing every plan twice (a 20-step test episode)."""
    bare = make_orchard_env("hybrid", seed=4, render_camera=False, max_steps=20)
    bare.set_seed(4)
    bare.reset()
    expert = PushAndGraspExpert(TransformedEnv(bare, make_orchard_shield()))
    assert expert._episode_limit() == 20

    def rehearse(overrides, worst=None, blind=False):
        out = {"variant": dict(overrides), "blind": blind, "grasped": False, "entrapment": 0, "severe": 0,
               "rigid": 0, "steps": 20, "pruned": False}
        return {**out, "overridden": 0} if expert.forecasts(overrides) else out

    monkeypatch.setattr(expert, "rehearse", rehearse)
    assert expert.choose_variant() == {}
    assert len(expert.rehearsals) == 2
