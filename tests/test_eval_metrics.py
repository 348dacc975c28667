"""Metric definitions (paper section 3.3) on synthetic records and rollouts."""

import pytest
import torch
from tensordict import TensorDict

from _paper_table3 import METHODS, SCENARIOS, TABLE3, paper_records
from pushavoid_trl.evaluation.metrics import EpisodeRecord, aggregate, group_records, record_from_rollout
from pushavoid_trl.perception.classes import FLEXIBLE


def rec(**kw):
    base = dict(method="m", scenario="s", seed=0, localized=True, grasped=False, harvested=False,
                harmful_collision=False, time_s=10.0, steps=100)
    base.update(kw)
    return EpisodeRecord(**base)


def test_denominators_follow_the_paper():
    recs = [
        rec(grasped=True, harvested=True, harmful_collision=True, time_s=8.0),
        rec(grasped=True, harvested=True, time_s=10.0),
        rec(grasped=True, harmful_collision=True, time_s=20.0),  # harmful but not harvested: not counted
        rec(time_s=30.0),
        rec(localized=False, grasped=True, harvested=True, harmful_collision=True, time_s=1.0),  # never seen
    ]
    c = aggregate(recs)
    assert c.n_episodes == 5 and c.n_localized == 4
    assert c.grasp == (3, 4)
    assert c.harvest == (2, 4)
    assert c.collision == (1, 2)
    assert c.times == (8.0, 10.0, 20.0, 30.0)
    assert aggregate(recs, time_basis="harvested").times == (8.0, 10.0)


def test_time_basis_matches_paper_pooling():
    """Figure 12d's pooled times (RRT 14.83 s, AE-TD3 10.98 s) come out only when every localized attempt
    counts; over harvested episodes they would be 14.55 s and 10.90 s."""
    recs = paper_records(spread=0.0)
    by_m = group_records(recs, ("method",))
    loc = {m: sum(aggregate(by_m[(m,)], "localized").times) / 80 for m in METHODS}
    hv = {m: aggregate(by_m[(m,)], "harvested") for m in METHODS}
    assert round(loc["rrt_connect"], 2) == pytest.approx(14.83, abs=0.006)
    assert round(loc["ae_td3"], 2) == pytest.approx(10.98, abs=0.006)
    assert sum(hv["rrt_connect"].times) / len(hv["rrt_connect"].times) == pytest.approx(14.553, abs=1e-3)
    assert sum(hv["ae_td3"].times) / len(hv["ae_td3"].times) == pytest.approx(10.898, abs=1e-3)


def test_paper_records_reproduce_table3_counts():
    groups = group_records(paper_records(), ("scenario", "method"))
    for s in SCENARIOS:
        for m in METHODS:
            c = aggregate(groups[(s, m)])
            g, h, col, _ = TABLE3[s][m]
            assert 100 * c.n_grasped / c.n_localized == pytest.approx(g)
            assert 100 * c.n_harvested / c.n_localized == pytest.approx(h)
            assert 100 * c.n_harmful / c.n_harvested == pytest.approx(col, abs=0.05)


def test_record_validation_names_the_episode():
    with pytest.raises(ValueError, match="harvested but not grasped"):
        rec(harvested=True)
    with pytest.raises(ValueError, match="time_s"):
        rec(time_s=-1.0)
    with pytest.raises(ValueError, match="time_basis"):
        aggregate([rec()], time_basis="all")
    with pytest.raises(ValueError, match="not an EpisodeRecord field"):
        group_records([rec()], ("algo",))


def _rollout(t=8, harvest_at=5, done_at=6, rigid_at=None, entrap_at=None, fruit_seen_at=2, planning=0.0,
             severe_at=None):
    n = 16
    sim_time = torch.arange(1, t + 1, dtype=torch.float32)[:, None] * 0.05
    grasped = torch.zeros(t, 1, dtype=torch.bool)
    grasped[3:] = True
    harvested = torch.zeros(t, 1, dtype=torch.bool)
    if harvest_at is not None:
        harvested[harvest_at:] = True
    rigid = torch.zeros(t, 1, dtype=torch.bool)
    entrap = torch.zeros(t, 1, dtype=torch.bool)
    if rigid_at is not None:
        rigid[rigid_at] = True
    if entrap_at is not None:
        entrap[entrap_at] = True
    severe = torch.zeros(t, 1, dtype=torch.bool)
    if severe_at is not None:
        severe[severe_at] = entrap[severe_at] = True  # a severe entrapment is an entrapment
    done = torch.zeros(t, 1, dtype=torch.bool)
    done[done_at] = True
    sem = torch.zeros(t, n, 4)
    sem[..., FLEXIBLE] = 1.0
    valid = torch.zeros(t, n, dtype=torch.bool)
    valid[:, :4] = True
    if fruit_seen_at is not None:
        sem[fruit_seen_at:, 2, :] = torch.tensor([0.0, 0.8, 0.2, 0.0])
    info = dict(grasped=grasped, harvested=harvested, rigid_contact=rigid, entrapment=entrap,
                severe_entrapment=severe, sim_time=sim_time)
    planner = torch.zeros(t, 1)
    planner[0] = planning
    nxt = TensorDict(
        info=TensorDict(info, [t]), done=done,
        gaussians=TensorDict(valid=valid, sem=sem, batch_size=[t]), batch_size=[t],
    )
    return TensorDict(next=nxt, planner=TensorDict(time_s=planner, batch_size=[t]), batch_size=[t])


def test_record_from_rollout_reads_the_info_keys():
    r = record_from_rollout(_rollout(planning=0.7), method="rrt_connect", scenario="rigid", seed=3)
    assert (r.localized, r.grasped, r.harvested, r.harmful_collision) == (True, True, True, False)
    assert r.steps == 6  # up to and including the first harvested step (index 5)
    assert r.planning_s == pytest.approx(0.7)
    assert r.time_s == pytest.approx(6 * 0.05 + 0.7)
    assert (r.method, r.scenario, r.seed) == ("rrt_connect", "rigid", 3)


def test_record_from_rollout_collisions_failures_and_done_cut():
    # severe entrapment counts as harmful; a failure runs to done, and steps after done are ignored
    r = record_from_rollout(_rollout(harvest_at=None, done_at=4, severe_at=2), method="td3", scenario="s", seed=0)
    assert (r.harvested, r.harmful_collision, r.steps) == (False, True, 5)
    assert r.time_s == pytest.approx(5 * 0.05)
    # a short (benign) entrapment is not a harmful collision (paper section 3.3: benign pushes do not count)
    r = record_from_rollout(_rollout(entrap_at=2), method="td3", scenario="s", seed=0)
    assert r.harvested and not r.harmful_collision
    # rigid contact at any step before the harvest is harmful, not only at the last step
    r = record_from_rollout(_rollout(rigid_at=1), method="td3", scenario="s", seed=0)
    assert r.harvested and r.harmful_collision
    # a rigid contact after the episode's done is not this episode's
    r = record_from_rollout(_rollout(harvest_at=None, done_at=4, rigid_at=6), method="td3", scenario="s", seed=0)
    assert not r.harmful_collision
    # fruit never seen by perception -> not localized (Gaussians of flexible class only)
    r = record_from_rollout(_rollout(fruit_seen_at=None), method="td3", scenario="s", seed=0)
    assert not r.localized


def test_record_from_rollout_localized_key_and_errors():
    td = _rollout(fruit_seen_at=None)
    td["next", "info", "localized"] = torch.ones(8, 1, dtype=torch.bool)
    assert record_from_rollout(td, method="a", scenario="s", seed=0, localized_key=("info", "localized")).localized
    del td["next", "gaussians"]
    with pytest.raises(KeyError, match="localized"):
        record_from_rollout(td, method="a", scenario="s", seed=0)
    del td["next", "info", "sim_time"]
    with pytest.raises(KeyError, match="sim_time"):
        record_from_rollout(td, method="a", scenario="s", seed=0, localized_key=("info", "localized"))
    with pytest.raises(ValueError, match="batch shape"):
        record_from_rollout(_rollout().unsqueeze(0), method="a", scenario="s", seed=0)


def test_episode_any_covers_every_step_of_each_episode():
    from pushavoid_trl.evaluation.metrics import episode_any

    # two envs' trajectories interleaved in one flat batch; trajectory 7 collides at its first step only
    flag = torch.tensor([1, 0, 0, 0, 0, 1, 0], dtype=torch.bool)
    done = torch.tensor([0, 0, 1, 0, 1, 0, 1], dtype=torch.bool)
    traj = torch.tensor([7, 8, 7, 8, 8, 9, 9])
    assert episode_any(flag, done, traj).tolist() == [True, False, True]
    # without ids: one env's consecutive steps, cut after each done
    assert episode_any(flag, done).tolist() == [True, False, True]
    with pytest.raises(ValueError, match="same length"):
        episode_any(flag, done[:3])
