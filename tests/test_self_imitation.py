"""Self-imitation demos (``recipes/collect_expert.py labels=learner``): the learner drives, explores, and is its own
label; repeated scenes give several explored rollouts of one scene."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from recipes import collect_expert

ROOT = Path(__file__).resolve().parents[1]
BC_ACTOR = ROOT / "assets" / "checkpoints" / "bc.pt"


def _cfg(tmp_path: Path, **over):
    cfg = OmegaConf.load(ROOT / "recipes" / "conf" / "collect_expert.yaml")
    cfg.pop("hydra")
    cfg.merge_with({"episodes": 2, "scenarios": ["single_flexible"], "max_steps": 15, "only_successful": False,
                    "num_envs": 2, "out_dir": str(tmp_path / "self"), "max_transitions": 100, "seed": 5000000,
                    "learner": str(BC_ACTOR), "labels": "learner", "explore_eps": 0.5, "scene_repeats": 2, **over})
    return cfg


def test_a_self_labelled_collection_stores_what_the_learner_executed_on_repeated_scenes(tmp_path):
    collect_expert.collect(_cfg(tmp_path))
    rows = collect_expert.read_log(tmp_path / "self" / "episodes.csv")
    assert [int(r["seed"]) for r in rows] == [5000000, 5000000]  # one scene, two rollouts
    rb = collect_expert.make_buffer(tmp_path / "self" / "buffer", 100)
    rb.loads(tmp_path / "self" / "buffer")
    td = rb[:]
    # the label is the executed primitive (what the next step's previous_primitive one-hot records) ...
    assert td["expert_index"].shape == td["episode"].shape  # one per row, as the expert's: the two kinds merge
    assert torch.equal(td["expert_index"], td["next", "previous_primitive"].argmax(-1))
    # ... and the stored preference vector is the one the shield executed
    assert torch.equal(td["action"].argmax(-1), td["expert_index"].reshape(-1))
    a, b = (td[td["episode"] == e] for e in (0, 1))
    assert torch.equal(a["observation"][0], b["observation"][0])  # the same scene and reset ...
    assert not torch.equal(a["expert_index"], b["expert_index"])  # ... explored apart (eps 0.5)


@pytest.mark.parametrize("wrappers", [{"direct_place": True}, {"direct_place": True, "low_grasp": True}])
def test_a_self_labelled_collection_under_direct_place_and_low_grasp_runs_on_the_batched_pipeline(tmp_path, wrappers):
    """DirectPlace and LowGrasp find their keys (proprio, action_mask, is_init) in the batched pipeline, and the
    stored label is still what ran."""
    collect_expert.collect(_cfg(tmp_path, explore_eps=0.0, scene_repeats=1, **wrappers))
    rb = collect_expert.make_buffer(tmp_path / "self" / "buffer", 100)
    rb.loads(tmp_path / "self" / "buffer")
    td = rb[:]
    assert torch.equal(td["action"].argmax(-1), td["expert_index"].reshape(-1))


@pytest.mark.parametrize("over,match", [
    ({"labels": "teacher"}, "labels must be 'expert' or 'learner'"),
    ({"learner": None}, "labels=learner: .*learner=<actor checkpoint>"),
    ({"handover": [5, 10]}, "labels=learner: .*no handover"),
    ({"labels": "expert", "learner": None, "explore_eps": 0.1}, "explore_eps: only a learner"),
    ({"explore_eps": 1.5}, r"explore_eps must lie in \[0, 1\]"),
    ({"scene_repeats": 0}, "scene_repeats must be a positive int"),
    ({"labels": "expert", "learner": None, "explore_eps": 0.0}, "scene_repeats: a scene replays"),
    ({"labels": "expert", "learner": None, "explore_eps": 0.0, "scene_repeats": 1, "direct_place": True},
     "direct_place: only a learner"),
    ({"direct_place": "yes"}, "direct_place must be true or false"),
    ({"low_grasp": 1}, "low_grasp must be true or false"),
    ({"labels": "expert", "learner": None, "explore_eps": 0.0, "scene_repeats": 1, "low_grasp": True},
     "low_grasp: only a learner"),
])
def test_bad_self_imitation_config_is_named(tmp_path, over, match):
    with pytest.raises(ValueError, match=match):
        collect_expert.check_config(_cfg(tmp_path, **over))
