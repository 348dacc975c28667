"""The batched evaluator (``runner.orchard_episodes``): a learned method's episodes on one batched env give the
records that ``orchard_episode`` gives one env per episode, a reused env slot included; the config key and the
grouping that ``run_evaluation`` does."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from pushavoid_trl.evaluation import runner
from pushavoid_trl.evaluation.methods import load_policy as _REAL_LOAD_POLICY
from pushavoid_trl.evaluation.runner import (EpisodeSpec, check_config, dispatch_order, make_jobs, orchard_episode,
                                             orchard_episodes)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ROOT = Path(__file__).resolve().parents[1]
CKPTS = ROOT / "assets" / "checkpoints"


def _spec(trial: int, max_steps: int, method: str = "td3", video: bool = False) -> EpisodeSpec:
    return EpisodeSpec(method, "hybrid", trial, runner.paired_seed(3, "hybrid", trial), max_steps,
                       str(CKPTS / f"{method}.pt") if method in runner.LEARNED else None, video)


def _recording_policy(monkeypatch, calls: list):
    """Wrap the evaluator's policy loader so every policy call's observation and action are kept."""
    from pushavoid_trl.evaluation import methods

    load = _REAL_LOAD_POLICY  # the real loader underneath, not an earlier wrapper

    def wrapped(*args, **kwargs):
        actor = load(*args, **kwargs)

        def policy(td):
            out = actor(td)
            calls.append((out["observation"].clone(), out["action"].clone()))
            return out
        return policy
    monkeypatch.setattr(methods, "load_policy", wrapped)


def _per_spec(calls: list, steps: list[int], n: int) -> list[list]:
    """Split a batched run's policy calls (rows of (n, ...)) into each spec's, replaying the slot queue."""
    out, slot, nxt = [[] for _ in steps], list(range(n)), n
    for obs, act in calls:
        for i, k in enumerate(slot):
            if k is None:
                continue
            out[k].append((obs[i], act[i]))
            if len(out[k]) == steps[k]:
                slot[i], nxt = (nxt if nxt < len(steps) else None), nxt + 1
    return out


def test_batched_episodes_give_the_per_episode_records_with_a_reused_env_slot(monkeypatch):
    # 3 specs on 2 envs: one slot runs a second spec after a partial reset; the step caps differ, so the slots
    # finish at different steps and the refilled slot runs beside one in mid-episode
    # AE-TD3: the paper's method, shielded (the shield's per-env state goes through the partial reset too)
    specs = [_spec(0, 12, "ae_td3"), _spec(1, 20, "ae_td3"), _spec(2, 15, "ae_td3")]
    b_calls, s_calls = [], []
    _recording_policy(monkeypatch, b_calls)
    batched = orchard_episodes(specs, num_envs=2)
    single = []
    for s in specs:
        _recording_policy(monkeypatch, calls := [])
        single.append(orchard_episode(s))
        s_calls.append(calls)
    assert [o.record for o in batched] == [o.record for o in single]
    # beyond the records: every step of every episode saw the same observation (float32 rounding of the
    # batched reductions, docs/speed.md) and the policy took the same action, the reset frames included
    steps = [o.record.steps for o in single]
    for k, (b, s) in enumerate(zip(_per_spec(b_calls, steps, 2), s_calls)):
        assert len(b) == len(s) == steps[k]
        for t, ((bo, ba), (so, sa)) in enumerate(zip(b, s)):
            torch.testing.assert_close(bo, so, rtol=0, atol=1e-5, msg=f"spec {k} step {t}: observation")
            torch.testing.assert_close(ba, sa, rtol=0, atol=1e-5, msg=f"spec {k} step {t}: action")
    # different scenes: the comparison is not trivially true
    assert not torch.equal(s_calls[0][0][0], s_calls[1][0][0])


def test_orchard_episodes_refuses_what_it_cannot_batch():
    with pytest.raises(ValueError, match="learned methods without video"):
        orchard_episodes([_spec(0, 5, method="expert")], 2)
    with pytest.raises(ValueError, match="learned methods without video"):
        orchard_episodes([_spec(0, 5, video=True)], 2)
    with pytest.raises(ValueError, match="one method, scenario"):
        orchard_episodes([_spec(0, 5), _spec(1, 5, method="ae_td3")], 2)
    with pytest.raises(ValueError, match="num_envs"):
        orchard_episodes([_spec(0, 5)], 0)


def _cfg(**kw):
    return dict(methods=["td3"], scenarios=["hybrid"], trials=1, seed=0, reference="td3",
                time_basis="localized", max_steps=5, **kw)


@pytest.mark.parametrize("bad", [0, -1, 2.5, "8", True])
def test_a_bad_envs_per_worker_is_named(bad):
    with pytest.raises(ValueError, match="envs_per_worker"):
        check_config(_cfg(envs_per_worker=bad))


def test_jobs_batch_learned_episodes_without_video_and_keep_the_rest_single():
    specs = [_spec(t, 5, m, video=t == 0) for t in range(5) for m in ("td3", "expert")]
    jobs = make_jobs(specs, "f:g", envs_per_worker=8, workers=2)
    batched = [j for j in jobs if j[2] is not None]
    # the 4 td3 trials without video: split in two chunks (one per worker), each on a 2-env batch
    assert [tuple(s.trial for s in j[1]) for j in batched] == [(1, 2), (3, 4)] and all(j[2] == 2 for j in batched)
    singles = [j[1][0] for j in jobs if j[2] is None]
    assert {(s.method, s.trial) for s in singles} == {("td3", 0)} | {("expert", t) for t in range(5)}
    assert sorted(id(s) for j in jobs for s in j[1]) == sorted(id(s) for s in specs)  # each spec once
    assert all(j[2] is None for j in make_jobs(specs, "f:g", envs_per_worker=1, workers=2))
    # as many groups as workers: one job per group, its specs queued on up to envs_per_worker envs
    two = [_spec(t, 5, m) for t in range(5) for m in ("td3", "ae_td3")]
    jobs = make_jobs(two, "f:g", envs_per_worker=3, workers=2)
    assert [(j[1][0].method, len(j[1]), j[2]) for j in jobs] == [("td3", 5, 3), ("ae_td3", 5, 3)]


def test_dispatch_sends_the_longest_jobs_first_batched_then_filmed_then_planners():
    specs = ([_spec(t, 5, "rrt_connect") for t in range(3)] + [_spec(t, 5, "td3", video=t == 0) for t in range(7)]
             + [_spec(t, 5, "ae_td3", video=t == 0) for t in range(4)])
    jobs = make_jobs(specs, "f:g", envs_per_worker=8, workers=2)
    order = dispatch_order(jobs)
    assert sorted(map(id, order)) == sorted(map(id, jobs))  # the same jobs, reordered
    kinds = [("batched", len(j[1])) if j[2] is not None else ("video" if j[1][0].record_video else "single", 1)
             for j in order]
    assert kinds == [("batched", 6), ("batched", 3), ("video", 1), ("video", 1),
                     ("single", 1), ("single", 1), ("single", 1)]
    assert [j[1][0].method for j in order if j[2] is not None] == ["td3", "ae_td3"]
    assert [j[1][0].trial for j in order if j[2] is None and not j[1][0].record_video] == [0, 1, 2]  # stable


def test_run_evaluation_writes_the_same_records_batched_as_one_env_per_episode(tmp_path):
    """The whole evaluator on the real pipeline: envs_per_worker=2 (3 trials: a reused slot) vs 1, same
    records.csv, rows in spec order."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    def config(*overrides):
        with initialize_config_dir(config_dir=str(ROOT / "recipes" / "conf"), version_base="1.3"):
            return OmegaConf.to_container(compose(config_name="evaluate", overrides=list(overrides)), resolve=True)

    common = ("methods=[td3]", "reference=td3", "scenarios=[rigid]", "trials=3", "max_steps=6", "video=false",
              f"checkpoints_dir={ROOT / 'assets' / 'checkpoints'}")
    runner.run_evaluation(config(*common, "envs_per_worker=2"), tmp_path / "batched")
    runner.run_evaluation(config(*common, "envs_per_worker=1"), tmp_path / "single")
    batched, single = ((tmp_path / d / "records.csv").read_text() for d in ("batched", "single"))
    assert batched == single and len(batched.splitlines()) == 4
