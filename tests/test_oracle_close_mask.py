"""benchmarks/oracle_close_mask.py masks 'close' exactly while the task's detector has a branch in the cage."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("oracle_close_mask", ROOT / "benchmarks" / "oracle_close_mask.py")
oracle = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(oracle)
CLOSE = oracle.CLOSE


def test_close_is_masked_only_in_the_envs_with_a_branch_in_the_cage_and_never_as_the_last_choice():
    mask = torch.ones(3, 8, dtype=torch.bool)
    mask[2] = False
    mask[2, CLOSE] = True  # env 2: 'close' is all that is feasible
    td = TensorDict({"action_mask": mask.clone(),
                     "info": {"entrapment": torch.tensor([[True], [False], [True]])}}, [3])
    out = oracle.mask_close_when_caged(td)["action_mask"]
    assert out[:, CLOSE].tolist() == [False, True, True]
    others = [i for i in range(8) if i != CLOSE]
    assert torch.equal(out[:, others], mask[:, others])


def test_a_step_without_the_detector_flag_is_named():
    td = TensorDict({"action_mask": torch.ones(1, 8, dtype=torch.bool)}, [1])
    with pytest.raises(KeyError, match="info/entrapment"):
        oracle.mask_close_when_caged(td)
