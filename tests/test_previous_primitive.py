"""``previous_primitive``: the one-hot of the primitive the last step executed (zeros after a reset, partial resets
per env), rebuilt exactly for stored demos that lack it, and read by an actor built with the option."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import step_mdp

from pushavoid_trl.modules.models import make_td3_actor
from pushavoid_trl.transforms.previous_primitive import (
    PREVIOUS_PRIMITIVE_KEY,
    PreviousPrimitive,
    previous_primitive_from_transitions,
)

INDEX = ("shield", "action_index")


def _td(index) -> TensorDict:
    index = torch.as_tensor(index).reshape(-1, 1)
    return TensorDict({INDEX: index}, batch_size=[index.shape[0]])


def test_the_one_hot_is_the_executed_primitive_and_zeros_before_the_first_step():
    out = PreviousPrimitive()._call(_td([-1, 0, 5, 7]))[PREVIOUS_PRIMITIVE_KEY]
    assert out.shape == (4, 8) and out.dtype == torch.float32
    assert out[0].sum() == 0
    assert out[1:].argmax(-1).tolist() == [0, 5, 7] and out[1:].sum(-1).tolist() == [1.0, 1.0, 1.0]


@pytest.mark.parametrize("bad, match", [([8], r"outside \[-1, 8\)"), ([-2], "outside")])
def test_an_index_outside_the_primitives_is_named(bad, match):
    with pytest.raises(ValueError, match=match):
        PreviousPrimitive()._call(_td(bad))


def test_a_missing_index_names_the_key():
    with pytest.raises(KeyError, match="action_index"):
        PreviousPrimitive()._call(TensorDict({}, batch_size=[1]))


def test_the_pipeline_writes_what_the_shield_executed_and_a_partial_reset_zeroes_only_its_env():
    import pushavoid_trl

    env = pushavoid_trl.make_env("random", seed=3, num_envs=2, max_steps=20)
    assert env.observation_spec[PREVIOUS_PRIMITIVE_KEY].shape == (2, 8)
    td = env.reset()
    assert td[PREVIOUS_PRIMITIVE_KEY].abs().sum() == 0
    for step in range(3):
        action = torch.full((2, 8), -1.0)
        action[0, 2 + step % 2] = 1.0  # +y, -y, +y
        action[1, 4] = 1.0  # +z
        td = env.step(td.set("action", action))
        executed = td["next", "shield", "action_index"].reshape(2)
        assert td["next", PREVIOUS_PRIMITIVE_KEY].argmax(-1).tolist() == executed.tolist()
        td = step_mdp(td)
    td.set("_reset", torch.tensor([[True], [False]]))
    kept = td[PREVIOUS_PRIMITIVE_KEY][1].clone()
    td = env.reset(td)
    assert td[PREVIOUS_PRIMITIVE_KEY][0].abs().sum() == 0
    assert torch.equal(td[PREVIOUS_PRIMITIVE_KEY][1], kept) and kept.sum() == 1


def test_stored_transitions_get_the_previous_primitive_the_env_would_have_written():
    """Two episodes of random preferences under a mask: the rebuilt keys equal the masked argmax of the row
    before (zeros on each episode's first row), and ``next`` holds the row's own."""
    g = torch.Generator().manual_seed(0)
    n = 7
    action = torch.rand(n, 8, generator=g) * 2 - 1
    mask = torch.rand(n, 8, generator=g) > 0.3
    mask[:, 0] = True
    episode = torch.tensor([0, 0, 0, 0, 1, 1, 1])
    data = TensorDict({"action": action, "action_mask": mask, "episode": episode}, batch_size=[n])
    previous_primitive_from_transitions(data)
    executed = action.masked_fill(~mask, float("-inf")).argmax(-1)
    assert data["next", PREVIOUS_PRIMITIVE_KEY].argmax(-1).tolist() == executed.tolist()
    prev = data[PREVIOUS_PRIMITIVE_KEY]
    assert prev[[0, 4]].abs().sum() == 0
    assert prev[[1, 2, 3, 5, 6]].argmax(-1).tolist() == executed[[0, 1, 2, 4, 5]].tolist()
    # without an episode id the boundaries come from ``next/done``
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[[3, 6]] = True
    data2 = TensorDict({"action": action, "action_mask": mask, ("next", "done"): done}, batch_size=[n])
    previous_primitive_from_transitions(data2)
    assert torch.equal(data2[PREVIOUS_PRIMITIVE_KEY], prev)


def test_an_actor_built_with_the_option_reads_the_previous_primitive():
    torch.manual_seed(0)
    spec = Bounded(-1.0, 1.0, (8,))
    actor = make_td3_actor(425, spec, (32, 32), previous_primitive_key=PREVIOUS_PRIMITIVE_KEY)
    assert list(actor.in_keys) == ["observation", PREVIOUS_PRIMITIVE_KEY]
    obs = torch.randn(1, 425)
    a = actor(TensorDict({"observation": obs, PREVIOUS_PRIMITIVE_KEY: torch.eye(8)[[2]]}, [1]))["action"]
    b = actor(TensorDict({"observation": obs, PREVIOUS_PRIMITIVE_KEY: torch.eye(8)[[3]]}, [1]))["action"]
    assert not torch.allclose(a, b)
    assert list(make_td3_actor(425, spec, (32, 32)).in_keys) == ["observation"]  # the paper's actor


def test_an_actor_file_saved_with_the_option_loads_reading_it_and_an_older_file_without_it(tmp_path):
    from pushavoid_trl.checkpoint import save_actor
    from pushavoid_trl.evaluation.methods import load_actor
    from tests.toy_env import ToyHarvestEnv

    env = ToyHarvestEnv()
    model = {"num_cells": [32, 32], "activation": "relu"}
    for flag, keys in ((True, ["observation", PREVIOUS_PRIMITIVE_KEY]), (None, ["observation"])):
        algo = {"name": "ae_td3"} if flag is None else {"name": "ae_td3", "previous_primitive": flag}
        actor = make_td3_actor(425, env.action_spec, (32, 32),
                               previous_primitive_key=PREVIOUS_PRIMITIVE_KEY if flag else None)
        path = save_actor(tmp_path / f"actor_{flag}.pt", actor.state_dict(), algo="ae_td3",
                          config={"algo": algo, "model": model})
        loaded, _ = load_actor(path, env)
        assert list(loaded.in_keys) == keys


def test_demos_without_the_key_get_it_rebuilt_and_a_round_that_cannot_be_rebuilt_is_named(tmp_path):
    from pushavoid_trl.algorithms.ae_td3 import load_bc_buffer, load_expert_buffer
    from pushavoid_trl.algorithms.base import ConfigError
    from tests.toy_env import compose, toy_overrides, write_expert_buffer

    demos = write_expert_buffer(tmp_path / "demos", n_frames=40)
    rb = load_expert_buffer(compose(toy_overrides("ae_td3", tmp_path / "run", demos)))
    stored = rb[: len(rb)]
    assert stored[PREVIOUS_PRIMITIVE_KEY].sum(-1).gt(0).float().mean() > 0.5  # the env wrote it, one-hot
    old = TensorDict({k: stored[k] for k in ("observation", "action", "action_mask")}, [len(rb)])
    old.set(("next", "done"), stored["next", "done"])
    old.memmap(tmp_path / "old_demos")
    rebuilt = load_expert_buffer(compose(toy_overrides("ae_td3", tmp_path / "run", tmp_path / "old_demos")))
    assert torch.equal(rebuilt[: len(rb)][PREVIOUS_PRIMITIVE_KEY], stored[PREVIOUS_PRIMITIVE_KEY])
    TensorDict({"observation": torch.randn(5, 425), "action": torch.rand(5, 8)}, [5]).memmap(tmp_path / "round")
    cfg = compose(toy_overrides("ae_td3", tmp_path / "run", demos) + [f"algo.bc.dagger_paths=[{tmp_path / 'round'}]"])
    with pytest.raises(ConfigError, match=r"dagger_paths\[0\].*previous_primitive"):
        load_bc_buffer(cfg, load_expert_buffer(cfg))
    TensorDict({"observation": torch.randn(5, 425), "action": torch.rand(5, 8)}, [5]).memmap(tmp_path / "bare")
    with pytest.raises(ConfigError, match=r"expert_path=.*bare.*action_mask"):
        load_expert_buffer(compose(toy_overrides("ae_td3", tmp_path / "run", tmp_path / "bare")))
