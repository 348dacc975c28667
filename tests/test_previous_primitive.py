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


def test_the_history_holds_the_last_k_executed_primitives_and_demos_get_it_rebuilt_as_the_env_wrote_it():
    """``make_env(primitive_history=3)``: torchrl's ``CatFrames`` over ``previous_primitive``, oldest first, zeros
    after a (partial) reset; ``primitive_history_from_transitions`` on the same rows, stored per episode without
    the key, gives the same tensors, ``next`` included."""
    import pushavoid_trl
    from pushavoid_trl.transforms.previous_primitive import PRIMITIVE_HISTORY_KEY, primitive_history_from_transitions

    env = pushavoid_trl.make_env("random", seed=3, num_envs=2, max_steps=20, primitive_history=3)
    assert env.observation_spec[PRIMITIVE_HISTORY_KEY].shape == (2, 24)
    td = env.reset()
    assert td[PRIMITIVE_HISTORY_KEY].abs().sum() == 0
    g = torch.Generator().manual_seed(0)
    keys = (PREVIOUS_PRIMITIVE_KEY, PRIMITIVE_HISTORY_KEY, ("next", PREVIOUS_PRIMITIVE_KEY),
            ("next", PRIMITIVE_HISTORY_KEY))
    episodes: dict[tuple[int, int], list] = {}
    episode = [0, 0]
    for step in range(6):
        td = env.step(td.set("action", torch.rand(2, 8, generator=g) * 2 - 1))
        for i in range(2):
            episodes.setdefault((i, episode[i]), []).append(td[i].select(*keys).clone())
        hist = td["next", PRIMITIVE_HISTORY_KEY]
        assert torch.equal(hist[:, -8:], td["next", PREVIOUS_PRIMITIVE_KEY])  # the newest block is the last step's
        assert torch.equal(hist[:, :16], td[PRIMITIVE_HISTORY_KEY][:, 8:])  # the window moves on by one
        td = step_mdp(td)
        if step == 2:
            kept = td[PRIMITIVE_HISTORY_KEY][1].clone()
            td = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
            assert td[PRIMITIVE_HISTORY_KEY][0].abs().sum() == 0 and torch.equal(td[PRIMITIVE_HISTORY_KEY][1], kept)
            episode[0] += 1
    rows = torch.cat([torch.stack(r).set("episode", torch.full((len(r),), j)) for j, r in enumerate(episodes.values())])
    stored = rows.exclude(PRIMITIVE_HISTORY_KEY, ("next", PRIMITIVE_HISTORY_KEY))
    primitive_history_from_transitions(stored, 3)
    assert torch.equal(stored[PRIMITIVE_HISTORY_KEY], rows[PRIMITIVE_HISTORY_KEY])
    assert torch.equal(stored["next", PRIMITIVE_HISTORY_KEY], rows["next", PRIMITIVE_HISTORY_KEY])


@pytest.mark.parametrize("bad", [0, 1, 2.5, True])
def test_a_history_length_below_two_or_not_an_int_is_named(bad):
    from pushavoid_trl.transforms.previous_primitive import make_primitive_history, primitive_history_from_transitions

    with pytest.raises(ValueError, match="history length"):
        make_primitive_history(bad)
    with pytest.raises(ValueError, match="history length"):
        primitive_history_from_transitions(TensorDict({PREVIOUS_PRIMITIVE_KEY: torch.zeros(2, 8)}, [2]), bad)


def test_an_actor_file_that_reads_the_history_names_the_env_option_it_needs(tmp_path):
    from pushavoid_trl.checkpoint import save_actor
    from pushavoid_trl.evaluation.methods import checkpoint_env_options, load_actor
    from pushavoid_trl.transforms.previous_primitive import PRIMITIVE_HISTORY_KEY
    from tests.toy_env import ToyHarvestEnv

    env = ToyHarvestEnv()
    actor = make_td3_actor(425, env.action_spec, (32, 32), previous_primitive_key=PRIMITIVE_HISTORY_KEY,
                           history_length=4)
    assert actor.module[0].module[0].in_features == 425 + 32  # torchrl's MLP: its first Linear
    algo = {"name": "bc", "previous_primitive": True, "primitive_history": 4}
    path = save_actor(tmp_path / "actor.pt", actor.state_dict(), algo="bc",
                      config={"algo": algo, "model": {"num_cells": [32, 32], "activation": "relu"}})
    assert checkpoint_env_options(path) == {"primitive_history": 4}
    assert checkpoint_env_options(None) == {}
    with pytest.raises(ValueError, match=r"primitive_history.*make_env\(\.\.\., primitive_history=4\)"):
        load_actor(path, env)


def test_the_evaluator_builds_the_history_an_actor_file_reads_one_env_and_batched(tmp_path):
    from pushavoid_trl.checkpoint import save_actor
    from pushavoid_trl.evaluation import runner
    from pushavoid_trl.transforms.previous_primitive import PRIMITIVE_HISTORY_KEY

    torch.manual_seed(0)
    actor = make_td3_actor(425, Bounded(-1.0, 1.0, (8,)), (32, 32), previous_primitive_key=PRIMITIVE_HISTORY_KEY,
                           history_length=3)
    path = save_actor(tmp_path / "bc.pt", actor.state_dict(), algo="bc",
                      config={"algo": {"name": "bc", "previous_primitive": True, "primitive_history": 3},
                              "model": {"num_cells": [32, 32], "activation": "relu"}})
    specs = [runner.EpisodeSpec("bc", "single_flexible", t, runner.paired_seed(3, "single_flexible", t), 6, str(path),
                                False) for t in range(2)]
    one = runner.orchard_episode(specs[0])
    batched = runner.orchard_episodes(specs, num_envs=2)
    assert one.record.steps == 6 and [o.record.steps for o in batched] == [6, 6]
    assert batched[0].record == one.record


def test_demos_get_the_history_an_actor_with_the_option_reads_and_bc_samples_it(tmp_path):
    from pushavoid_trl.algorithms.ae_td3 import load_bc_buffer, load_expert_buffer
    from pushavoid_trl.transforms.previous_primitive import PRIMITIVE_HISTORY_KEY
    from tests.toy_env import compose, toy_overrides, write_expert_buffer

    demos = write_expert_buffer(tmp_path / "demos", n_frames=40)
    cfg = compose(toy_overrides("ae_td3", tmp_path / "run", demos) + ["algo.primitive_history=3"])
    stored = load_expert_buffer(cfg)
    rows = stored[: len(stored)]
    assert rows[PRIMITIVE_HISTORY_KEY].shape == (40, 24) and rows["next", PRIMITIVE_HISTORY_KEY].shape == (40, 24)
    assert torch.equal(rows[PRIMITIVE_HISTORY_KEY][:, -8:], rows[PREVIOUS_PRIMITIVE_KEY])
    assert PRIMITIVE_HISTORY_KEY in load_bc_buffer(cfg, stored).sample(4).keys()
