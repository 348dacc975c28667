"""The exact copy of a one-env pipeline that checks the expert's plans (pushavoid_trl.modules.pipeline_copy)."""
from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import step_mdp

import pushavoid_trl
from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.evaluation.seeding import seed_pipeline, seeded_components
from pushavoid_trl.modules.expert import ExpertConfig, PushAndGraspExpert
from pushavoid_trl.modules.pipeline_copy import PipelineCopy, snapshot_transform, supports_copy
from pushavoid_trl.testing.policies import FruitSeekingRandomPreferences
from pushavoid_trl.transforms.shield import ActionShield

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _walk(env, policy, td, steps: int, copy_env=None, copy_td=None):
    """Step ``env`` (and, given, ``copy_env`` with the same actions) ``steps`` times; the tensordicts of every step."""
    out, copies = [], []
    for _ in range(steps):
        td = policy(td)
        step = env.step(td)
        out.append(step)
        if copy_env is not None:
            copy_td["action"] = td["action"].clone()
            copy_step = copy_env.step(copy_td)
            copies.append(copy_step)
            copy_td = step_mdp(copy_step)
        td = step_mdp(step)
    return out, copies, td


def _assert_same(a, b, where: str) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True)), where
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), f"{where}: {key} differs"


def test_a_snapshot_shares_no_generator_or_map_with_its_pipeline():
    env = pushavoid_trl.make_env("hybrid", seed=3)
    td = env.reset()
    env.step(FruitSeekingRandomPreferences(3)(td))
    snap = snapshot_transform(env.transform)
    real_parts, snap_parts = list(env.transform), list(snap)
    assert [type(t) for t in snap_parts] == [type(t) for t in real_parts]  # ActionShield stays an ActionShield
    assert any(isinstance(t, ActionShield) for t in snap_parts)
    real_seeded = seeded_components(env)
    snap_seeded = [c for t in snap_parts for c in (getattr(t, "segmenter", None), t) if c is not None
                   and getattr(c, "generator", None) is not None]
    assert len(snap_seeded) == len(real_seeded) == 2  # the segmenter's and the map's generators
    for real, copy in zip(real_seeded, snap_seeded):
        assert copy.generator is not real.generator
        assert torch.equal(copy.generator.get_state(), real.generator.get_state())
    real_map = next(t for t in real_parts if getattr(t, "map", None) is not None)
    snap_map = next(t for t in snap_parts if getattr(t, "map", None) is not None)
    assert snap_map.map is not real_map.map and (snap_map.map == real_map.map).all()


def test_a_copy_steps_exactly_as_its_pipeline_and_leaves_it_as_it_was():
    """Started 15 steps into a seeded walk beside a rigid branch, the copy and the pipeline, given the same actions,
    give the same tensordict, every key, for 25 steps (the shield overriding some): camera, detector noise, map,
    render, shield and task flags alike. The pipeline itself goes on as a second pipeline that was never copied."""
    def pipeline():
        env = pushavoid_trl.make_env("hybrid", seed=1)
        return env, env.reset(), FruitSeekingRandomPreferences(3, bias=0.7)

    env, td, policy = pipeline()
    _, _, td = _walk(env, policy, td, 15)
    assert supports_copy(env)
    copy_env, copy_td = PipelineCopy(env, lambda: make_orchard_env("hybrid")).start(td)
    steps, copies, _ = _walk(env, policy, td, 25, copy_env, copy_td)
    for k, (a, b) in enumerate(zip(steps, copies)):
        _assert_same(a, b, f"step {k}")
    assert sum(int(s["next", "shield", "overridden"]) for s in steps) > 0, "the shield never acted: a weak check"

    ref_env, ref_td, ref_policy = pipeline()
    ref_steps, _, _ = _walk(ref_env, ref_policy, ref_td, 40)
    for k, (a, b) in enumerate(zip(steps, ref_steps[15:])):
        _assert_same(a, b, f"uncopied pipeline, step {15 + k}")


def test_a_pipeline_rehearsal_counts_what_the_pipeline_then_does():
    """The expert's rehearsal of its rule plan through the pipeline's copy, from the episode's first step, reports the
    entrapment, rigid-contact and grasp that the same plan then has in the pipeline (``hybrid`` seed 0: 13 trapped
    steps in its first 60)."""
    env = pushavoid_trl.make_env("hybrid", seed=0, max_steps=60)
    # place_steps=0: in a 60-step episode every grasp is too late to place the fruit, and the count is of grasps
    expert = PushAndGraspExpert(env, action_key="expert_index", pref_key="action",
                                config=ExpertConfig(lookahead=False, place_steps=0))
    assert expert.pipeline_copy is not None
    seed_pipeline(env, 0)
    td = expert(env.reset())  # plans the rule and keeps the pipeline's tensordict, where a rehearsal starts
    rehearsal = expert.rehearse_through_pipeline({})
    counts = {"entrapment": 0, "severe": 0, "rigid": 0, "steps": 0, "grasped": False}
    while True:
        td = env.step(td)
        nxt = td["next"]
        counts["steps"] += 1
        for name, key in (("entrapment", "entrapment"), ("severe", "severe_entrapment"), ("rigid", "rigid_contact")):
            counts[name] += int(nxt["info", key])
        counts["grasped"] |= bool(nxt["info", "grasped"])
        if bool(nxt["done"]):
            break
        td = expert(step_mdp(td))
    assert counts["entrapment"] > 0, "nothing to count: a weak check"
    assert {k: rehearsal[k] for k in counts} == counts


def test_a_batched_pipeline_has_no_copy_and_its_experts_check_through_the_blind_forecast():
    env = pushavoid_trl.make_env("hybrid", seed=0, num_envs=2)
    assert not supports_copy(env)
    with pytest.raises(ValueError, match="one unbatched TransformedEnv"):
        PipelineCopy(env, lambda: None)
    from pushavoid_trl.modules.expert import BatchedExpert

    batched = BatchedExpert(env, action_key="expert_index", pref_key="action")
    assert all(e.pipeline_copy is None and e.blind_forecast is not None for e in batched.experts)


def test_every_rehearsal_beside_a_rigid_branch_runs_through_the_pipelines_copy_and_needs_no_check(monkeypatch):
    """The default (``pipeline_rehearsals``), driving one pipeline: each plan rehearses through its exact copy, none
    through the forecast, and no plan is checked again; without the pipeline's tensordict (no step yet) the forecast
    serves."""
    from torchrl.envs import TransformedEnv

    from pushavoid_trl.modules.expert import LOOKAHEAD_VARIANTS
    from pushavoid_trl.transforms.orchard_shield import make_orchard_shield

    bare = make_orchard_env("hybrid", seed=4, render_camera=False)
    bare.set_seed(4)
    td = bare.reset()
    expert = PushAndGraspExpert(TransformedEnv(bare, make_orchard_shield()))
    assert expert.cfg.pipeline_rehearsals and expert.forecasts({})

    def through_pipeline(overrides, worst=None):  # the second plan grasps cleanly
        clean = overrides == LOOKAHEAD_VARIANTS[1]
        return {"variant": dict(overrides), "through": "pipeline", "grasped": True, "entrapment": 0 if clean else 9,
                "severe": 0, "rigid": 0, "steps": 100, "pruned": False, "overridden": 0}

    def no_forecast(*args, **kwargs):
        raise AssertionError("a rehearsal ran through the forecast where the pipeline's copy serves")

    monkeypatch.setattr(expert, "rehearse_through_pipeline", through_pipeline)
    monkeypatch.setattr(expert, "_drive_rehearsal", no_forecast)
    monkeypatch.setattr(expert, "replay_history", lambda: None)
    expert._td = td
    assert expert.choose_variant() == LOOKAHEAD_VARIANTS[1]
    assert [r["variant"] for r in expert.rehearsals] == [dict(v) for v in LOOKAHEAD_VARIANTS[:2]]
    assert all(r["through"] == "pipeline" and "checked" not in r for r in expert.rehearsals)
    expert._td = None
    with pytest.raises(AssertionError, match="through the forecast"):
        expert.rehearse({})


def test_a_forecast_grasp_is_kept_only_if_its_pipeline_check_is_clean_and_takes_the_checks_counts(monkeypatch):
    """Driving one pipeline, the check of a forecast grasp about to become the best runs through the pipeline's
    copy, not the blind forecast: the rule, clean in the forecast, strikes the rigid branch there and loses to the
    next plan, whose checked counts (not its forecast's) it then carries."""
    from torchrl.envs import TransformedEnv

    from pushavoid_trl.modules.expert import LOOKAHEAD_VARIANTS
    from pushavoid_trl.transforms.orchard_shield import make_orchard_shield

    bare = make_orchard_env("hybrid", seed=4, render_camera=False)
    bare.set_seed(4)
    td = bare.reset()
    expert = PushAndGraspExpert(TransformedEnv(bare, make_orchard_shield()),
                                config=ExpertConfig(pipeline_rehearsals=False))
    assert expert.pipeline_copy is not None
    expert._td = td  # forward keeps the pipeline's tensordict there

    def rehearse(overrides, worst=None, blind=False):  # every plan grasps cleanly through the forecast
        assert not blind, "the blind forecast ran where the pipeline's copy checks"
        return {"variant": dict(overrides), "grasped": True, "entrapment": 0, "severe": 0, "rigid": 0, "steps": 100,
                "pruned": False, "overridden": 10}

    def through_pipeline(overrides, worst=None):  # the rule strikes; the next plan traps 2 steps
        rule = overrides == LOOKAHEAD_VARIANTS[0]
        return {"variant": dict(overrides), "through": "pipeline", "grasped": True, "entrapment": 2, "severe": 0,
                "rigid": 3 if rule else 0, "steps": 90, "pruned": False, "overridden": 0}

    monkeypatch.setattr(expert, "rehearse", rehearse)
    monkeypatch.setattr(expert, "rehearse_through_pipeline", through_pipeline)
    assert expert.choose_variant() == LOOKAHEAD_VARIANTS[1]
    kept = expert.rehearsals[2]
    assert kept["checked"] == "pipeline" and (kept["entrapment"], kept["rigid"], kept["steps"]) == (2, 0, 90)
    assert kept["forecast"]["entrapment"] == 0 and kept["forecast"]["steps"] == 100
    assert [r.get("through") for r in expert.rehearsals[:4]] == [None, "pipeline", None, "pipeline"]


def test_a_forecast_search_that_never_grasps_searches_again_through_the_pipelines_copy(monkeypatch):
    """Where no plan grasps through the forecast (``hybrid`` seed 2, session 31: the padded truth overrode 400-494 of
    600 steps of every plan), the expert driving one pipeline ranks the plans again through its exact copy, the
    near-fruit plans included, and adopts that search's best: there the shield lets the plans through."""
    from torchrl.envs import TransformedEnv

    from pushavoid_trl.modules.expert import LOOKAHEAD_VARIANTS, NEAR_FRUIT_VARIANTS
    from pushavoid_trl.transforms.orchard_shield import make_orchard_shield

    bare = make_orchard_env("hybrid", seed=4, render_camera=False)
    bare.set_seed(4)
    td = bare.reset()
    expert = PushAndGraspExpert(TransformedEnv(bare, make_orchard_shield()),
                                config=ExpertConfig(pipeline_rehearsals=False))
    expert._td = td
    plans = expert.variants()
    assert all(v in plans for v in NEAR_FRUIT_VARIANTS)
    near = NEAR_FRUIT_VARIANTS[0]

    def forecast(sub_expert, obs, out, worst, forecast=None):  # through the forecast nothing grasps
        assert forecast is expert.forecast
        return {**out, "grasped": False, "entrapment": 0, "severe": 0, "rigid": 0, "steps": 600, "pruned": False,
                "overridden": 500}

    def through_pipeline(overrides, worst=None):  # through the pipeline a near-fruit plan grasps cleanly
        clean = overrides == near
        return {"variant": dict(overrides), "through": "pipeline", "grasped": clean, "entrapment": 0 if clean else 5,
                "severe": 0, "rigid": 0, "steps": 120, "pruned": False, "overridden": 0}

    monkeypatch.setattr(expert, "replay_history", lambda: None)
    monkeypatch.setattr(expert, "_drive_rehearsal", forecast)
    monkeypatch.setattr(expert, "rehearse_through_pipeline", through_pipeline)
    assert expert.choose_variant() == near
    assert expert.variants() == plans  # not the unforecast set: the near-fruit plans stay
    n = len(plans)
    assert [r.get("through") for r in expert.rehearsals[:n]] == [None] * n
    stop = plans.index(near) + 1  # a clean grasp with no trapped step ends the search
    assert [r["variant"] for r in expert.rehearsals[n:]] == [dict(v) for v in plans[:stop]]
    assert all(r["through"] == "pipeline" for r in expert.rehearsals[n:])
    assert not any(r["variant"] == dict(LOOKAHEAD_VARIANTS[0]) and r.get("through") is None
                   for r in expert.rehearsals[n:])
