"""recipes/collect_expert.py: demonstrations land in a LazyMemmapStorage replay buffer on disk, a rerun resumes
from what is on disk, only the configured keys are stored, and bad config values fail at start."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("collect_expert", ROOT / "recipes" / "collect_expert.py")
collect_expert = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(collect_expert)


def _cfg(tmp_path, **over):
    cfg = OmegaConf.load(ROOT / "recipes" / "conf" / "collect_expert.yaml")
    cfg.pop("hydra")
    cfg.merge_with({"episodes": 2, "scenarios": ["single_flexible"], "render_camera": False, "pipeline": "raw",
                    "store_keys": RAW_KEYS, "out_dir": str(tmp_path / "expert"), "max_transitions": 5000, **over})
    return cfg


RAW_KEYS = ["arm", "gripper", "task", "action", "expert_action", "next/arm", "next/gripper", "next/task",
            "next/reward", "next/done", "next/terminated", "next/truncated"]


def test_full_pipeline_collection_stores_the_425_observation_and_the_preference_action(tmp_path):
    cfg = OmegaConf.load(ROOT / "recipes" / "conf" / "collect_expert.yaml")
    cfg.pop("hydra")
    cfg.merge_with({"episodes": 1, "scenarios": ["single_flexible"], "out_dir": str(tmp_path / "full"),
                    "max_transitions": 2000})
    out = collect_expert.collect(cfg)
    assert out["successes"] == 1
    rb = collect_expert.make_buffer(tmp_path / "full" / "buffer", 2000)
    rb.loads(tmp_path / "full" / "buffer")
    data = rb[:]
    assert data["observation"].shape[1:] == (425,) and torch.isfinite(data["observation"]).all()
    a = data["action"]
    # the expert's graded preference vector: its choice alone at +1, the rest ranked in [-1, 0.8]
    assert a.shape[1:] == (8,) and (a >= -1).all() and ((a == 1).sum(-1) == 1).all()
    assert (a.argmax(-1) == data["expert_index"].reshape(-1)).all()
    assert "camera" not in data.keys() and "gaussians" not in data.keys()
    # the executed primitive before each step is stored, and rebuilding it from action and action_mask (what
    # older demos need) gives the same rows
    from pushavoid_trl.transforms import previous_primitive_from_transitions
    stored = data["previous_primitive"]
    assert stored[0].sum() == 0 and (stored[1:].sum(-1) == 1).all()
    rebuilt = previous_primitive_from_transitions(data.exclude("previous_primitive", ("next", "previous_primitive")))
    assert torch.equal(rebuilt["previous_primitive"], stored)
    assert torch.equal(rebuilt["next", "previous_primitive"], data["next", "previous_primitive"])


def test_collects_resumes_and_stores_only_the_configured_keys(tmp_path):
    first = collect_expert.collect(_cfg(tmp_path))
    assert first["successes"] == 2 and first["transitions"] > 300
    second = collect_expert.collect(_cfg(tmp_path, episodes=3))  # resumes: runs episode 2 only
    rows = collect_expert.read_log(tmp_path / "expert" / "episodes.csv")
    assert [int(r["episode"]) for r in rows] == [0, 1, 2] and [int(r["seed"]) for r in rows] == [0, 1, 2]
    rb = collect_expert.make_buffer(tmp_path / "expert" / "buffer", 5000)
    rb.loads(tmp_path / "expert" / "buffer")
    assert len(rb) == second["transitions"] == sum(int(r["steps"]) for r in rows)
    ep = rb["episode"]
    assert ep.unique().tolist() == [0, 1, 2]
    data = rb[:]
    assert "camera" not in data.keys() and ("next", "camera") not in data.keys(include_nested=True)
    assert "info" not in data.keys()
    pref, idx = data["expert_action"], data["action"]
    assert torch.equal(pref.argmax(-1), idx)
    # each stored episode ends in the harvest (terminated, not truncated)
    last = torch.cat([torch.nonzero(ep == e).max().reshape(1) for e in (0, 1, 2)])
    assert data["next", "terminated"][last].all() and not data["next", "truncated"][last].any()


def test_refuses_to_overwrite_without_resume(tmp_path):
    collect_expert.collect(_cfg(tmp_path, episodes=1))
    with pytest.raises(ValueError, match="resume=true"):
        collect_expert.collect(_cfg(tmp_path, episodes=2, resume=False))


@pytest.mark.parametrize("over, match", [({"episodes": 0}, "episodes"), ({"scenarios": ["orchard"]}, "orchard"),
                                         ({"store_keys": ["action", "camera/depth"]}, "camera/depth"),
                                         ({"max_transitions": 10}, "max_transitions"),
                                         ({"first_episode": 2}, "first_episode"),
                                         ({"expert": {"finger_pusj": False}}, "finger_pusj")])
def test_bad_config_values_fail_at_start_naming_them(tmp_path, over, match):
    with pytest.raises(ValueError, match=match):
        collect_expert.collect(_cfg(tmp_path, **over))


def test_two_shards_merge_into_the_buffer_one_process_would_write(tmp_path):
    """Shards keep global episode indices and seeds, so the merge equals one process's collection."""
    short = {"max_steps": 40, "only_successful": False, "scenarios": ["rigid"]}
    collect_expert.collect(_cfg(tmp_path, episodes=2, out_dir=str(tmp_path / "whole"), **short))
    collect_expert.collect(_cfg(tmp_path, episodes=1, out_dir=str(tmp_path / "s0"), **short))
    collect_expert.collect(_cfg(tmp_path, episodes=2, first_episode=1, out_dir=str(tmp_path / "s1"), **short))
    out = collect_expert.merge([str(tmp_path / "s1"), str(tmp_path / "s0")], str(tmp_path / "merged"), 5000)
    assert out["episodes"] == 2
    whole, merged = (collect_expert.make_buffer(tmp_path / d / "buffer", 5000) for d in ("whole", "merged"))
    whole.loads(tmp_path / "whole" / "buffer")
    merged.loads(tmp_path / "merged" / "buffer")
    a, b = whole[:], merged[:]
    order = torch.argsort(b["episode"] * 10_000 + torch.arange(len(b)), stable=True)  # merged: s1 first
    assert torch.equal(a["episode"], b["episode"][order]) and torch.equal(a["seed"], b["seed"][order])
    assert torch.equal(a["action"], b["action"][order]) and (a["next", "arm"] == b["next", "arm"][order]).all()
    rows = collect_expert.read_log(tmp_path / "merged" / "episodes.csv")
    assert [r["seed"] for r in rows] == ["0", "1"]
    with pytest.raises(ValueError, match="repeats episodes"):
        collect_expert.merge([str(tmp_path / "s0"), str(tmp_path / "whole")], str(tmp_path / "again"), 5000)


def test_only_scenarios_collects_one_familys_share_of_a_mixture_numbered_and_seeded_as_in_the_whole(tmp_path):
    mix = {"max_steps": 40, "only_successful": False, "scenarios": ["single_flexible", "rigid"], "episodes": 4}
    collect_expert.collect(_cfg(tmp_path, only_scenarios=["rigid"], **mix))
    rows = collect_expert.read_log(tmp_path / "expert" / "episodes.csv")
    assert [(r["episode"], r["seed"], r["scenario"]) for r in rows] == [("1", "1", "rigid"), ("3", "3", "rigid")]
    with pytest.raises(ValueError, match="only_scenarios"):
        collect_expert.collect(_cfg(tmp_path, only_scenarios=["hybrid"], out_dir=str(tmp_path / "bad"), **mix))


def test_a_merge_with_only_scenarios_keeps_those_families_rows_and_log_lines(tmp_path):
    mix = {"max_steps": 40, "only_successful": False, "scenarios": ["single_flexible", "rigid"], "episodes": 4}
    collect_expert.collect(_cfg(tmp_path, **mix))
    out = collect_expert.merge([str(tmp_path / "expert")], str(tmp_path / "rigid"), 5000, only_scenarios=["rigid"])
    assert out["episodes"] == 2
    rows = collect_expert.read_log(tmp_path / "rigid" / "episodes.csv")
    assert [(r["episode"], r["scenario"]) for r in rows] == [("1", "rigid"), ("3", "rigid")]
    whole, kept = (collect_expert.make_buffer(tmp_path / d / "buffer", 5000) for d in ("expert", "rigid"))
    whole.loads(tmp_path / "expert" / "buffer")
    kept.loads(tmp_path / "rigid" / "buffer")
    a, b = whole[:], kept[:]
    rigid = (a["episode"] % 2 == 1).reshape(len(a))
    assert len(b) == int(rigid.sum()) > 0 and out["transitions"] == len(b)
    assert torch.equal(a["episode"][rigid], b["episode"]) and torch.equal(a["action"][rigid], b["action"])
    with pytest.raises(ValueError, match="only_scenarios"):
        collect_expert.merge([str(tmp_path / "expert")], str(tmp_path / "bad"), 5000, only_scenarios=["orchard"])


def test_the_expert_section_is_overridable_from_the_command_line():
    """``expert={finger_push: false}`` as typed after ``collect_expert.py`` (Hydra's struct mode refuses new keys
    in a mapping, so the section defaults to null)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "conf"), version_base="1.3"):
        cfg = compose("collect_expert", overrides=["expert={finger_push: false}"])
    assert collect_expert.expert_config(cfg).finger_push is False


def test_the_expert_section_configures_the_expert_the_paper_push_included(tmp_path):
    assert collect_expert.expert_config(_cfg(tmp_path)).finger_push  # the default: the push onto a finger
    paper = collect_expert.expert_config(_cfg(tmp_path, expert={"finger_push": False, "grasp_heights": [0.0]}))
    assert paper.finger_push is False and paper.grasp_heights == (0.0,) and isinstance(paper.grasp_heights, tuple)


def test_batched_collection_gives_each_episode_as_its_own_env_does(tmp_path):
    """``num_envs=2`` runs the episodes two at a time on one batched pipeline (one expert per env, partial
    resets); each episode keeps its index and seed, the expert takes the same primitive at every step and the
    shield masks the same ones as on one unbatched env. The batched IK and splat render round differently
    (~1e-7), so the stored floats agree to a tolerance, not bit for bit (measured: 2 of 25,500 observation floats
    differ, by 1.03e-3, a rendered pixel)."""
    over = {"episodes": 3, "scenarios": ["multi_flexible", "hybrid"], "max_steps": 20, "only_successful": False}
    for name, n in (("one", 1), ("two", 2)):
        cfg = OmegaConf.load(ROOT / "recipes" / "conf" / "collect_expert.yaml")
        cfg.pop("hydra")
        cfg.merge_with({**over, "num_envs": n, "out_dir": str(tmp_path / name), "max_transitions": 100})
        collect_expert.collect(cfg)
    one, two = (collect_expert.make_buffer(tmp_path / d / "buffer", 100) for d in ("one", "two"))
    one.loads(tmp_path / "one" / "buffer")
    two.loads(tmp_path / "two" / "buffer")
    a, b = one[:], two[:]
    # episodes 0 and 2 (multi_flexible) ran side by side, episode 1 (hybrid) alone on its own env
    order = lambda d: torch.argsort(d["episode"] * 1000 + torch.arange(len(d)), stable=True)  # noqa: E731
    a, b = a[order(a)], b[order(b)]
    assert a["episode"].unique().tolist() == [0, 1, 2] and torch.equal(a["episode"], b["episode"])
    assert torch.equal(a["seed"], b["seed"]) and torch.equal(a["expert_index"], b["expert_index"])
    assert torch.equal(a["action_mask"], b["action_mask"])
    assert torch.equal(a["previous_primitive"], b["previous_primitive"])
    torch.testing.assert_close(a["action"], b["action"], rtol=0, atol=1e-5)
    torch.testing.assert_close(a["observation"], b["observation"], rtol=0, atol=2e-3)
    assert int(((a["observation"] - b["observation"]).abs() > 1e-5).sum()) <= 10
    rows = lambda d: [{k: r[k] for k in ("episode", "seed", "scenario", "steps")}  # noqa: E731
                      for r in sorted(collect_expert.read_log(tmp_path / d / "episodes.csv"),
                                      key=lambda r: int(r["episode"]))]
    assert rows("one") == rows("two")


def test_num_envs_must_be_a_positive_int(tmp_path):
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="num_envs"):
            collect_expert.collect(_cfg(tmp_path, num_envs=bad))


@pytest.mark.parametrize("scenario, families", [("lab", ["single_flexible", "multi_flexible", "rigid", "hybrid"]),
                                                 ("random", ["random"])])
def test_a_missing_demo_folder_is_collected_on_the_training_scenarios_families(tmp_path, monkeypatch, capsys,
                                                                               scenario, families):
    # recipes/train.py scenario=lab on a fresh clone: the mixture's name is not a scene family collect() knows
    seen = {}
    monkeypatch.setattr(collect_expert, "collect", lambda conf: seen.update(conf=conf))
    cfg = OmegaConf.create({"algo": {"bc": {"expert_path": str(tmp_path / "demos"), "collect_episodes": 8,
                                            "collect_only_successful": False}},
                            "env": {"max_steps": 600}, "scenario": {"name": scenario}, "seed": 3})
    assert collect_expert.ensure_expert_demos(cfg) == tmp_path / "demos"
    conf = seen["conf"]
    assert list(conf.scenarios) == families and conf.episodes == 8 and conf.seed == 3 and conf.resume
    assert "is missing expert demonstrations: collecting 8" in capsys.readouterr().out
    collect_expert.check_config(conf)  # the families pass collect()'s own validation


def test_merging_parts_whose_rows_differ_in_shape_names_the_key(tmp_path):
    check_mergeable = collect_expert.check_mergeable
    demos = TensorDict({"expert_index": torch.zeros(4, dtype=torch.long), "observation": torch.zeros(4, 425)}, [4])
    old_self = TensorDict({"expert_index": torch.zeros(4, 1, dtype=torch.long), "observation": torch.zeros(4, 425)},
                          [4])
    check_mergeable(demos, demos.clone(), tmp_path)
    with pytest.raises(ValueError, match=r"'expert_index' as \(1,\) a row, the earlier parts as \(\)"):
        check_mergeable(demos, old_self, tmp_path)
    with pytest.raises(ValueError, match="cage_sensor"):
        check_mergeable(demos, demos.clone().set("cage_sensor", torch.zeros(4, 1)), tmp_path)
