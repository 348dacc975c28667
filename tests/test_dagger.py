"""DAgger: the learner drives, the privileged expert labels every visited state, and BC clones demos + rounds.

The mixture policy executes the expert on ``expert_share`` of the steps (seeded); a DAgger round stores the
expert's label as ``action``; a hand-over collection lets the learner drive for a seeded number of steps and stores
only the expert's steps after it takes over; ``algo.bc.dagger_paths`` adds the rounds to BC's data and nothing
else."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from pushavoid_trl.algorithms.ae_td3 import load_bc_buffer, load_expert_buffer
from pushavoid_trl.algorithms.base import ConfigError
from pushavoid_trl.modules.dagger import ExpertLabelledPolicy, HandoverPolicy, TriggeredHandoverPolicy
from pushavoid_trl.modules.random_policy import RandomPolicy
from recipes.utils import validate_config
from tests.toy_env import compose, toy_overrides

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("collect_expert", ROOT / "recipes" / "collect_expert.py")
collect_expert = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(collect_expert)
BC_ACTOR = ROOT / "assets" / "checkpoints" / "bc.pt"
AE_TD3_ACTOR = ROOT / "assets" / "checkpoints" / "ae_td3.pt"
TD3_ACTOR = ROOT / "assets" / "checkpoints" / "td3.pt"  # a learner that leaves the expert's path at once


class _Writes(TensorDictModuleBase):
    def __init__(self, key: str, value: float) -> None:
        super().__init__()
        self.key, self.value = key, value
        self.in_keys, self.out_keys = ["observation"], [key]

    def forward(self, td):
        td.set(self.key, torch.full((*td.batch_size, 8), self.value))
        return td


def _mix(share: float, seed: int = 0) -> tuple[ExpertLabelledPolicy, TensorDict]:
    policy = ExpertLabelledPolicy(_Writes("expert_action", 1.0), _Writes("action", -1.0), expert_share=share,
                                  seed=seed)
    return policy, policy(TensorDict({"observation": torch.zeros(20000, 3)}, batch_size=[20000]))


@pytest.mark.parametrize("share", [0.0, 0.25, 1.0])
def test_mixture_executes_the_expert_on_its_share_of_steps_and_always_keeps_its_label(share):
    _, td = _mix(share)
    executed = td["expert_executed"]
    assert (td["expert_action"] == 1.0).all()  # the label is the expert's on every step
    assert (td["action"][executed] == 1.0).all() and (td["action"][~executed] == -1.0).all()
    assert abs(executed.float().mean().item() - share) < 0.01  # 20,000 Bernoulli draws: sd 0.003


def test_mixture_draws_are_reproducible_from_the_seed():
    assert torch.equal(_mix(0.5, seed=3)[1]["expert_executed"], _mix(0.5, seed=3)[1]["expert_executed"])
    assert not torch.equal(_mix(0.5, seed=3)[1]["expert_executed"], _mix(0.5, seed=4)[1]["expert_executed"])


def test_manual_seed_restarts_the_draws_and_a_seeded_learners_from_the_next_seed():
    policy, first = _mix(0.5, seed=3)
    perturbed = ExpertLabelledPolicy(_Writes("expert_action", 1.0), RandomPolicy("one_hot", n=6, seed=0),
                                     expert_share=0.5, seed=0)
    td = TensorDict({"observation": torch.zeros(20000, 3)}, batch_size=[20000])
    policy.manual_seed(3)
    perturbed.manual_seed(3)
    assert torch.equal(policy(td.clone())["expert_executed"], first["expert_executed"])
    out = perturbed(td.clone())
    assert torch.equal(out["expert_executed"], first["expert_executed"])
    assert torch.equal(out["action"][~out["expert_executed"]],
                       RandomPolicy("one_hot", n=6, seed=4)(td.clone())["action"][~out["expert_executed"]])


def test_expert_share_outside_unit_interval_is_named():
    with pytest.raises(ValueError, match="expert_share"):
        _mix(1.5)


def _collect_cfg(tmp_path: Path, name: str, **over):
    cfg = OmegaConf.load(ROOT / "recipes" / "conf" / "collect_expert.yaml")
    cfg.pop("hydra")
    cfg.merge_with({"episodes": 1, "scenarios": ["single_flexible"], "max_steps": 25, "only_successful": False,
                    "out_dir": str(tmp_path / name), "max_transitions": 100, **over})
    return cfg


def _stored(tmp_path: Path, name: str) -> TensorDict:
    rb = collect_expert.make_buffer(tmp_path / name / "buffer", 100)
    rb.loads(tmp_path / name / "buffer")
    return rb[:]


def test_dagger_round_stores_the_experts_label_on_the_states_the_learner_drove_to(tmp_path):
    collect_expert.collect(_collect_cfg(tmp_path, "expert"))
    collect_expert.collect(_collect_cfg(tmp_path, "share1", learner=str(BC_ACTOR), expert_share=1.0))
    collect_expert.collect(_collect_cfg(tmp_path, "share0", learner=str(TD3_ACTOR), expert_share=0.0))
    expert, share1, share0 = (_stored(tmp_path, n) for n in ("expert", "share1", "share0"))
    # expert_share 1 is the expert's own collection: the same states, the same labels
    assert share1["expert_executed"].all()
    assert torch.equal(share1["observation"], expert["observation"])
    assert torch.equal(share1["action"], expert["action"])
    # expert_share 0: the learner drove (other states), and every stored action is the expert's graded label
    assert not share0["expert_executed"].any()
    assert not torch.equal(share0["next", "observation"], expert["next", "observation"])
    a = share0["action"]
    assert ((a == 1).sum(-1) == 1).all() and (a.argmax(-1) == share0["expert_index"].reshape(-1)).all()


def test_noise_injected_demos_store_the_experts_label_where_a_random_step_was_executed(tmp_path):
    collect_expert.collect(_collect_cfg(tmp_path, "expert", max_steps=60, max_transitions=200))
    collect_expert.collect(_collect_cfg(tmp_path, "dart", perturb_share=0.5, max_steps=60, max_transitions=200))
    expert, dart = (_stored(tmp_path, n) for n in ("expert", "dart"))
    executed = dart["expert_executed"]
    assert 0 < int((~executed).sum()) < len(executed)  # 60 steps at share 0.5: both kinds occur
    # the perturbed steps took the arm elsewhere: other states than the expert's own episode
    assert not torch.equal(dart["next", "observation"], expert["next", "observation"][: len(dart)])
    # every stored action is the expert's graded label, its +1 on the primitive the expert chose
    a = dart["action"]
    assert ((a == 1).sum(-1) == 1).all() and (a.argmax(-1) == dart["expert_index"].reshape(-1)).all()


def test_one_hot_random_policy_draws_cartesian_steps_from_its_seed():
    td = TensorDict({}, batch_size=[4000])
    a = RandomPolicy("one_hot", n=6, seed=3)(td.clone())["action"]
    assert ((a == 1).sum(-1) == 1).all() and ((a == -1).sum(-1) == 7).all()
    counts = torch.bincount(a.argmax(-1), minlength=8)
    assert counts[6:].sum() == 0 and (counts[:6] > 4000 / 6 * 0.85).all()  # uniform over the six motions
    assert torch.equal(a, RandomPolicy("one_hot", n=6, seed=3)(td.clone())["action"])
    reseeded = RandomPolicy("one_hot", n=6, seed=9)
    reseeded.manual_seed(3)
    assert torch.equal(a, reseeded(td.clone())["action"])
    with pytest.raises(ValueError, match="n must lie in"):
        RandomPolicy("one_hot", n=9)


@pytest.mark.parametrize(
    ("over", "match"),
    [({"perturb_share": 1.0}, r"perturb_share must lie in \[0, 1\)"),
     ({"perturb_share": 0.2, "learner": str(BC_ACTOR), "only_successful": False}, "pass one of them"),
     ({"perturb_share": 0.2, "pipeline": "raw"}, "perturb_share: .*pipeline=full"),
     ({"learner": "no/such/actor.pt"}, "learner='no/such/actor.pt'"),
     ({"learner": str(BC_ACTOR), "only_successful": True}, "only_successful=false"),
     ({"learner": str(BC_ACTOR), "pipeline": "raw"}, "pipeline=full"),
     ({"handover": [10, 20]}, "handover: .*learner="),
     ({"learner": str(BC_ACTOR), "handover": [20, 10]}, r"handover must be \[low, high\]"),
     ({"learner": str(BC_ACTOR), "handover": [10]}, r"handover must be \[low, high\]")],
)
def test_bad_dagger_round_config_is_named(tmp_path, over, match):
    with pytest.raises(ValueError, match=match):
        collect_expert.check_config(_collect_cfg(tmp_path, "bad", **over))


class _Expert(_Writes):
    """Writes +1 labels and counts how often it was told to plan afresh."""

    def __init__(self) -> None:
        super().__init__("expert_action", 1.0)
        self.starts = 0

    def start_over(self) -> None:
        self.starts += 1


def _handover_steps(policy: HandoverPolicy, steps: int) -> TensorDict:
    return torch.stack([policy(TensorDict({"observation": torch.zeros(1, 3)}, batch_size=[1])) for _ in range(steps)])


def test_handover_lets_the_learner_drive_then_the_expert_plan_afresh_and_drive_to_the_end():
    expert = _Expert()
    policy = HandoverPolicy(expert, _Writes("action", -1.0), handover=(3, 12), seed=5)
    k = policy.handover_step
    assert 3 <= k <= 12
    td = _handover_steps(policy, 20)[:, 0]
    executed = td["expert_executed"]
    assert not executed[:k].any() and executed[k:].all()
    assert (td["action"][:k] == -1).all() and (td["action"][k:] == 1).all()
    assert torch.equal(td["expert_action"], td["action"])  # before the hand-over the "label" is the learner's own
    assert expert.starts == 1  # planned afresh once, at the hand-over
    draws = set()
    for seed in range(40):
        policy.manual_seed(seed)  # a new episode: its own hand-over step, reproducible from the seed
        drawn = policy.handover_step
        draws.add(drawn)
        policy.manual_seed(seed)
        assert policy.handover_step == drawn
    assert draws <= set(range(3, 13)) and len(draws) > 5
    again = HandoverPolicy(_Expert(), _Writes("action", -1.0), handover=(3, 12), seed=5)
    assert again.handover_step == k


def test_triggered_handover_lets_the_learner_drive_until_the_trigger_first_fires():
    expert = _Expert()
    policy = TriggeredHandoverPolicy(expert, _Writes("action", -1.0), trigger_key=("info", "entrapment"))
    fired = [False, False, False, True, False, True, False]  # a branch enters the cage at step 3, leaves, comes back
    out = [policy(TensorDict({"observation": torch.zeros(1, 3), "info": {"entrapment": torch.tensor([[f]])}},
                             batch_size=[1])) for f in fired]
    executed = [bool(td["expert_executed"]) for td in out]
    assert executed == [False, False, False, True, True, True, True]  # the expert keeps it to the end
    assert expert.starts == 1
    policy.manual_seed(1)  # a new episode: the learner drives again
    assert not bool(policy(TensorDict({"observation": torch.zeros(1, 3), "info": {"entrapment": torch.tensor([[False]])}},
                                      batch_size=[1]))["expert_executed"])
    with pytest.raises(KeyError, match="entrapment"):
        policy(TensorDict({"observation": torch.zeros(1, 3)}, batch_size=[1]))


@pytest.mark.parametrize("handover", [(5, 2), (-1, 3), (2,), (1.5, 3)])
def test_bad_handover_range_is_named(handover):
    with pytest.raises(ValueError, match=r"handover must be \[low, high\], two ints with 0 <= low <= high"):
        HandoverPolicy(_Expert(), _Writes("action", -1.0), handover=handover, seed=0)


def test_handover_collection_stores_only_the_experts_steps_from_the_state_the_learner_left(tmp_path):
    collect_expert.collect(_collect_cfg(tmp_path, "expert", expert={"lookahead": False}))
    collect_expert.collect(_collect_cfg(tmp_path, "handover", learner=str(TD3_ACTOR), handover=[8, 8]))
    expert, handover = (_stored(tmp_path, n) for n in ("expert", "handover"))
    assert len(handover) == 25 - 8 and handover["expert_executed"].all()
    # the learner drove the first 8 steps elsewhere: the expert took over from another state than its own step 8
    assert not torch.equal(handover["observation"][0], expert["observation"][8])
    a = handover["action"]  # what the expert executed, its graded preference with +1 on its choice
    assert ((a == 1).sum(-1) == 1).all() and (a.argmax(-1) == handover["expert_index"].reshape(-1)).all()


def test_caged_handover_stores_the_lookahead_experts_steps_from_the_first_caged_state(tmp_path):
    # the shipped actor drives hybrid seed 3 until a branch enters its cage (its step 34's input, after 34 steps);
    # the expert (lookahead on: rehearsed from that state) drives the rest, and only its steps are stored
    cfg = _collect_cfg(tmp_path, "caged", learner=str(AE_TD3_ACTOR), handover="caged", cage_sensor=True,
                       scenarios=["hybrid"], seed=3, max_steps=45)
    collect_expert.collect(cfg)
    caged = _stored(tmp_path, "caged")
    assert len(caged) == 45 - 34 and caged["expert_executed"].all()
    assert caged["cage_sensor"][0].item() == 1.0  # the first stored state is the first caged one
    with pytest.raises(ValueError, match=r"or 'caged' \(the expert takes over when a branch first enters the cage\)"):
        collect_expert.check_config(_collect_cfg(tmp_path, "bad", learner=str(AE_TD3_ACTOR), handover="cagd"))


def _folder(path: Path, n: int, width: int = 16) -> Path:
    TensorDict({"observation": torch.randn(n, width), "action": torch.rand(n, 8) * 2 - 1},
               batch_size=[n]).memmap(path)
    return path


def test_bc_buffer_is_the_demos_plus_every_dagger_round_and_the_critics_buffer_the_demos_alone(tmp_path):
    demos, r1, r2 = _folder(tmp_path / "demos", 30), _folder(tmp_path / "r1", 20), _folder(tmp_path / "r2", 10)
    # the rounds here store observation and action only, as the paper's actor reads them
    paper_actor = ["algo.previous_primitive=false"]
    cfg = compose(toy_overrides("ae_td3", tmp_path / "run", demos) + [f"algo.bc.dagger_paths=[{r1},{r2}]"] + paper_actor)
    expert = load_expert_buffer(cfg)
    bc = load_bc_buffer(cfg, expert)
    assert len(expert) == 30 and len(bc) == 60
    rows = {tuple(o.tolist()) for o in bc[:60]["observation"]}
    for part in (demos, r1, r2):
        assert {tuple(o.tolist()) for o in TensorDict.load_memmap(part)["observation"]} <= rows
    no_rounds = compose(toy_overrides("ae_td3", tmp_path / "run", demos) + paper_actor)
    assert load_bc_buffer(no_rounds, expert) is expert


def test_missing_or_mismatched_dagger_round_is_named(tmp_path):
    demos = _folder(tmp_path / "demos", 30)
    cfg = compose(toy_overrides("ae_td3", tmp_path / "run", demos) + [f"algo.bc.dagger_paths=[{tmp_path / 'nope'}]"])
    with pytest.raises(ConfigError, match=r"algo\.bc\.dagger_paths\[0\]=.*nope.*does not exist"):
        validate_config(cfg)
    wide = _folder(tmp_path / "wide", 5, width=17)
    cfg = compose(toy_overrides("ae_td3", tmp_path / "run", demos) + [f"algo.bc.dagger_paths=[{wide}]",
                                                                      "algo.previous_primitive=false"])
    with pytest.raises(ConfigError, match=r"dagger_paths\[0\].*observation width 17"):
        load_bc_buffer(cfg, load_expert_buffer(cfg))
