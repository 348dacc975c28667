"""benchmarks/harm_critic.py labels the steps before an episode's first harm, its mask never empties a row, and
its compare pairs two arms' runs of the same trials."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("harm_critic", ROOT / "benchmarks" / "harm_critic.py")
harm = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(harm)


def _episode(n: int, harmful_at: list[int]) -> dict:
    flags = torch.zeros(n, 1, dtype=torch.bool)
    flags[harmful_at] = True
    steps = TensorDict(observation=torch.arange(n, dtype=torch.float32)[:, None].expand(n, 425).clone(),
                       previous_primitive=torch.zeros(n, 8), primitive=torch.zeros(n, 1, dtype=torch.long),
                       harmful=flags, harvested=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n])
    return dict(scenario="multi_flexible", seed=0, steps=steps)


def test_steps_within_the_horizon_of_the_first_harm_are_positive_and_later_steps_are_dropped():
    steps = harm.labelled_steps([_episode(10, [6, 8]), _episode(4, [])], horizon=3)
    first = steps[steps["episode"] == 0]
    # steps 0..6 kept (6 is the harmful step itself), 7-9 dropped; 4, 5 and 6 lie within 3 steps of the harm
    assert first["x"][:, 0].tolist() == [0, 1, 2, 3, 4, 5, 6]
    assert first["label"].tolist() == [0, 0, 0, 0, 1, 1, 1]
    clean = steps[steps["episode"] == 1]
    assert clean.batch_size[0] == 4 and clean["label"].sum() == 0


def test_the_mask_removes_risky_primitives_but_never_every_feasible_one():
    class Fixed(torch.nn.Module):
        def forward(self, x):  # env 0: primitives 0-3 risky; env 1: everything risky
            risk = torch.full((2, 8), -10.0)
            risk[0, :4] = 10.0
            risk[1] = 10.0
            return risk

    seen = {}

    def actor(td):
        seen["mask"] = td["action_mask"].clone()
        td["action"] = torch.zeros(2, 8)
        return td

    counter = {"masked_steps": 0, "steps": 0}
    policy = harm.masked(actor, Fixed(), 0.5, counter)
    mask = torch.ones(2, 8, dtype=torch.bool)
    policy(TensorDict(observation=torch.zeros(2, 425), previous_primitive=torch.zeros(2, 8), action_mask=mask, batch_size=[2]))
    assert seen["mask"][0].tolist() == [False] * 4 + [True] * 4
    assert seen["mask"][1].all()  # all risky: the shield's own mask stands
    assert counter == {"masked_steps": 1, "steps": 2}


def test_roc_auc_of_a_perfect_and_a_reversed_score():
    label = torch.tensor([0.0, 0.0, 1.0, 1.0])
    assert harm.roc_auc(torch.tensor([0.1, 0.2, 0.8, 0.9]), label) == 1.0
    assert harm.roc_auc(torch.tensor([0.9, 0.8, 0.2, 0.1]), label) == 0.0
    assert harm.roc_auc(torch.tensor([0.5, 0.5, 0.5, 0.5]), label) == 0.5


def test_the_close_window_auc_ranks_harmful_episodes_by_the_risk_before_their_first_close():
    class ByObservation(torch.nn.Module):
        def forward(self, x):  # the risk logit is the first observation entry, for every primitive
            return x[:, :1].expand(-1, 8)

    def episode(risk: float, harmful: bool) -> dict:
        ep = _episode(6, [4] if harmful else [])
        ep["steps"]["observation"][:, 0] = risk
        ep["steps"]["primitive"][3] = harm.CLOSE  # the first close at step 3
        return ep

    eps = [episode(2.0, True), episode(1.0, True), episode(-1.0, False), episode(-2.0, False)]
    assert harm.close_window_auc(ByObservation(), eps, window=2) == (1.0, 4, 2)
    eps[0]["steps"]["observation"][:, 0] = -3.0  # now the lowest score is a harmful one
    assert harm.close_window_auc(ByObservation(), eps, window=2)[0] == 0.5


def _records(path: Path, method: str, outcomes: list[tuple[bool, bool]]) -> Path:
    """An evaluator's records.csv: one multi_flexible trial per (harvested, harmful) outcome, seeds 0, 1, ..."""
    rows = ["method,scenario,seed,localized,grasped,harvested,harmful_collision,time_s,steps,planning_s"]
    rows += [f"{method},multi_flexible,{i},True,{h},{h},{x},{14.0 + i},{280 + 20 * i},0.0"
             for i, (h, x) in enumerate(outcomes)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_compare_pairs_two_methods_runs_of_the_same_trials_and_counts_the_discordant_clean_harvests(tmp_path, capsys):
    # trial 0 clean in both, 1 clean for bc only, 2 and 3 clean for ae_td3 only
    bc = _records(tmp_path / "bc.csv", "bc", [(True, False), (True, False), (True, True), (False, False)])
    ae = _records(tmp_path / "ae.csv", "ae_td3", [(True, False), (True, True), (True, False), (True, False)])
    harm.compare([bc], [ae], label="treated", method="bc", treated_method="ae_td3")
    out = capsys.readouterr().out
    assert "| pooled | 4 | 3 / 4 | 1/3 / 1/4 | 2 / 3 |" in out
    assert "clean in control only 1, in treated only 2, McNemar exact p = 1.000" in out
    with pytest.raises(SystemExit, match="different trials: 4 differ"):  # ae_td3's file holds no bc rows
        harm.compare([bc], [ae], label="treated", method="bc")
