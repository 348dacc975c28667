"""Checkpoints cannot run code: a crafted pickle is refused (and its code never runs), a corrupt file is named
as not a checkpoint, writes are atomic, and the committed actors load with weights_only=True and act as they
did before they were rewritten in the safe form (recipes/convert_checkpoints.py)."""
from __future__ import annotations

import os
import pickle
import random
from pathlib import Path

import numpy as np
import pytest
import torch

from pushavoid_trl.checkpoint import (
    CheckpointError,
    check_plain,
    load,
    load_actor_file,
    rng_state,
    save,
    set_rng_state,
)

ROOT = Path(__file__).resolve().parents[1]


class _RunsCode:
    """Unpickling this calls os.system: what a malicious checkpoint would carry."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("writer", ["torch.save", "pickle.dump"])
def test_a_checkpoint_whose_pickle_runs_code_is_refused_and_the_code_never_runs(tmp_path: Path, writer: str):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    payload = {"algo": "td3", "actor": {}, "config": {}, "hook": _RunsCode(marker)}
    if writer == "torch.save":
        torch.save(payload, path)
    else:
        with open(path, "wb") as f:
            pickle.dump(payload, f)
    with pytest.raises(CheckpointError, match=rf"{path}.*refused.*arbitrary unpickling.*posix\.system"):
        load(path)
    assert not marker.exists()


def test_load_policy_refuses_a_crafted_checkpoint_before_building_anything(tmp_path: Path):
    from pushavoid_trl.evaluation.methods import load_policy

    marker = tmp_path / "pwned"
    path = tmp_path / "td3.pt"
    torch.save({"algo": "td3", "actor": {}, "config": {}, "hook": _RunsCode(marker)}, path)
    with pytest.raises(CheckpointError, match="refused"):
        load_policy("td3", env=None, checkpoint=path)  # refused before the env is even looked at
    assert not marker.exists()


@pytest.mark.parametrize("content", [b"", b"12345 not a checkpoint\n", b"I12a\n.", b"PK\x03\x04truncated"])
def test_a_corrupt_file_is_named_and_called_not_a_checkpoint(tmp_path: Path, content: bytes):
    path = tmp_path / "broken.pt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match=rf"{path} is not a checkpoint"):
        load(path)


def test_a_truncated_real_checkpoint_is_not_a_checkpoint(tmp_path: Path):
    path = tmp_path / "td3.pt"
    path.write_bytes((ROOT / "assets" / "checkpoints" / "td3.pt").read_bytes()[:5000])
    with pytest.raises(CheckpointError, match=rf"{path} is not a checkpoint"):
        load_actor_file(path)


def test_a_run_state_is_not_an_actor_file(tmp_path: Path):
    path = save({"counters": {"frames": 1}}, tmp_path / "state.pt")
    with pytest.raises(CheckpointError, match="not an actor checkpoint"):
        load_actor_file(path)


def test_save_refuses_objects_that_would_need_unpickling(tmp_path: Path):
    with pytest.raises(TypeError, match=r"\['rng'\]\['numpy'\].*numpy"):
        save({"rng": {"numpy": np.zeros(3)}}, tmp_path / "x.pt")
    assert not list(tmp_path.iterdir())  # nothing written, not even a temp file


def test_rng_state_round_trips_through_a_weights_only_file(tmp_path: Path):
    random.seed(1), np.random.seed(2), torch.manual_seed(3)
    np.random.randn()  # numpy's cached-gaussian half of the state is set too
    path = save({"rng": rng_state()}, tmp_path / "rng.pt")
    expected = (random.random(), np.random.randn(), torch.rand(1))
    set_rng_state(load(path)["rng"])
    got = (random.random(), np.random.randn(), torch.rand(1))
    assert got[0] == expected[0] and got[1] == expected[1] and torch.equal(got[2], expected[2])


def test_check_plain_accepts_optimizer_and_scheduler_states():
    p = torch.nn.Parameter(torch.zeros(2))
    opt = torch.optim.Adam([p])
    p.grad = torch.ones(2)
    opt.step()
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="max")
    check_plain({"opt": opt.state_dict(), "sched": sched.state_dict()})


@pytest.mark.parametrize("algo", ["bc", "ae_td3", "td3", "ddpg", "sac", "dqn"])
def test_every_committed_actor_loads_weights_only_as_an_actor_file_of_its_algo(algo: str):
    path = ROOT / "assets" / "checkpoints" / f"{algo}.pt"
    saved = load_actor_file(path)
    assert saved["format"] == "pushavoid_trl.actor/1" and saved["algo"] == algo
    assert isinstance(saved["config"], dict) and set(saved["final_eval"]) >= {"success", "collision", "return"}
    torch.load(path, weights_only=True)


# the last two actors that recipes/convert_checkpoints.py rewrote (ddpg and sac of git 1383555) are kept in
# tests/data/converted_actors: every committed actor has been retrained since, natively in the new format
@pytest.mark.parametrize("algo", ["ddpg", "sac"])
def test_committed_checkpoints_load_weights_only_and_act_as_before_the_rewrite(algo: str):
    """tests/data/committed_checkpoint_actions.pt holds each converted actor's actions on 64 seeded
    observations, recorded from the files as they were before recipes/convert_checkpoints.py rewrote them."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("convert_checkpoints", ROOT / "recipes" / "convert_checkpoints.py")
    convert = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(convert)

    path = ROOT / "tests" / "data" / "converted_actors" / f"{algo}.pt"
    saved = load_actor_file(path)
    assert saved["format"] == "pushavoid_trl.actor/1" and saved["algo"] == algo
    assert isinstance(saved["config"], dict)
    torch.load(path, weights_only=True)  # the plain torch call accepts it too
    golden = load(ROOT / "tests" / "data" / "committed_checkpoint_actions.pt")[algo]
    # float32 tolerances, not bit equality: the golden actions were recorded on an Intel Xeon, and another CPU's
    # matmul kernels round the last bits differently (an AMD EPYC: 52 of 512 entries differ, by <= 5.4e-6); the
    # conversion itself is checked bit for bit on the machine that runs it (recipes/convert_checkpoints.py)
    torch.testing.assert_close(convert.reference_actions(saved), golden)
