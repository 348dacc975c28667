"""DDPGfD-style batches: a kept share of demo transitions in every online batch."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from pushavoid_trl.algorithms import ConfigError
from pushavoid_trl.algorithms.ae_td3 import mixed_batch


def _buffer(n: int, tag: float, extra: str) -> TensorDictReplayBuffer:
    td = TensorDict({
        "observation": torch.full((n, 4), tag), "action": torch.zeros(n, 8), extra: torch.zeros(n),
        "next": {"observation": torch.full((n, 4), tag), "reward": torch.zeros(n, 1),
                 "done": torch.zeros(n, 1, dtype=torch.bool), "terminated": torch.zeros(n, 1, dtype=torch.bool)},
    }, [n])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), generator=torch.Generator().manual_seed(0))
    rb.extend(td)
    return rb


@pytest.mark.parametrize("share,expected", [(0.25, 16), (0.5, 32), (0.0, 0)])
def test_every_batch_keeps_the_configured_demo_share(share: float, expected: int):
    online, demos = _buffer(100, 0.0, "step_count"), _buffer(50, 1.0, "episode")
    for _ in range(5):
        batch = mixed_batch(online, demos, 64, share)
        assert batch.shape == (64,)
        assert int((batch["observation"][:, 0] == 1.0).sum()) == expected
        assert "observation" in batch.keys() and ("next", "reward") in batch.keys(True)


def test_no_demo_buffer_samples_the_online_buffer_only():
    batch = mixed_batch(_buffer(100, 0.0, "step_count"), None, 32, 0.25)
    assert batch.shape == (32,) and bool((batch["observation"] == 0).all())


@pytest.mark.parametrize("share", [-0.1, 1.0, 1.5])
def test_a_demo_share_outside_0_1_is_named(share: float):
    with pytest.raises(ConfigError, match="algo.demo_share"):
        mixed_batch(_buffer(10, 0.0, "a"), _buffer(10, 1.0, "b"), 8, share)


def test_a_demo_buffer_without_td_keys_is_named():
    demos = _buffer(10, 1.0, "b")
    bare = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    bare.extend(demos.sample(10).exclude("next"))
    with pytest.raises(KeyError, match="demo batch lacks"):
        mixed_batch(_buffer(10, 0.0, "a"), bare, 8, 0.5)
