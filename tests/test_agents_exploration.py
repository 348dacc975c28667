"""PrimitiveSwitch (training) and EpisodeSeededSwitch (self-imitation demos): the executed primitive differs from the
greedy one on a controlled share of steps."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from pushavoid_trl.modules.exploration import EpisodeSeededSwitch, PrimitiveSwitch
from pushavoid_trl.modules.models import make_exploration

SPEC = Bounded(-1.0, 1.0, (8,))


def _batch(n: int, mask: bool = False) -> TensorDict:
    # a saturated tanh actor: primitive 2 at +1, the rest near -1 (Gaussian noise of 0.1 never flips it)
    action = torch.full((n, 8), -0.99)
    action[:, 2] = 1.0
    td = TensorDict({"action": action}, [n])
    if mask:
        m = torch.zeros(n, 8, dtype=torch.bool)
        m[:, [2, 5]] = True
        td["action_mask"] = m
    return td


@pytest.mark.parametrize("eps", [0.0, 0.1, 0.3])
def test_switch_rate_matches_epsilon(eps: float):
    module = PrimitiveSwitch(make_exploration("gaussian", SPEC, sigma_init=0.1, sigma_end=0.1), eps, seed=0)
    out = module(_batch(20000))
    frac = out["explore_switch"].float().mean().item()
    assert abs(frac - eps) < 0.01, frac
    assert bool((out["explore_switch"] == (out["action"].argmax(-1) != 2)).all())
    assert out["action"].abs().max() <= 1.0


def test_gaussian_noise_alone_never_changes_the_saturated_argmax():
    module = PrimitiveSwitch(make_exploration("gaussian", SPEC, sigma_init=0.1, sigma_end=0.1), 0.0, seed=0)
    assert module(_batch(5000))["explore_switch"].float().mean().item() == 0.0


def test_switches_go_to_unmasked_primitives_only():
    module = PrimitiveSwitch(make_exploration("gaussian", SPEC), 1.0, seed=1)
    out = module(_batch(1000, mask=True))
    assert bool((out["action"].argmax(-1) == 5).all())


def test_bad_epsilon_is_named():
    with pytest.raises(ValueError, match="switch_eps"):
        PrimitiveSwitch(make_exploration("gaussian", SPEC), 1.5)


class _Fixed(torch.nn.Module):
    """A stand-in actor: the saturated preferences of ``_batch`` (primitive 2 wins)."""

    in_keys, out_keys = ["observation"], ["action"]

    def forward(self, td):
        td["action"] = _batch(td.batch_size[0])["action"]
        return td


def _steps(switch: EpisodeSeededSwitch, n: int, steps: int) -> torch.Tensor:
    return torch.stack([switch(TensorDict({"observation": torch.zeros(n, 1)}, [n]))["action"].argmax(-1)
                        for _ in range(steps)])  # (steps, n) executed primitives


def test_an_episodes_switches_depend_on_its_seed_alone_not_on_its_slot():
    a = EpisodeSeededSwitch(_Fixed(), 0.3, 3)
    b = EpisodeSeededSwitch(_Fixed(), 0.3, 2)
    for slot, seed in enumerate((11, 12, 13)):
        a.reseed(slot, seed)
    b.reseed(0, 13)  # episode 13 in slot 0 here, slot 2 there
    b.reseed(1, 99)
    ra, rb = _steps(a, 3, 200), _steps(b, 2, 200)
    assert torch.equal(ra[:, 2], rb[:, 0])
    assert not torch.equal(ra[:, 0], ra[:, 1])  # another seed, other draws
    switched = ra != 2
    assert abs(switched.float().mean().item() - 0.3) < 0.06


def test_a_switch_never_hands_the_top_to_a_gripper_command():
    out = _steps(EpisodeSeededSwitch(_Fixed(), 1.0, 4), 4, 300)
    assert set(out.unique().tolist()) <= {0, 1, 3, 4, 5}  # never the greedy 2, never open (6) or close (7)
    assert _steps(EpisodeSeededSwitch(_Fixed(), 0.0, 4), 4, 50).eq(2).all()


@pytest.mark.parametrize("eps,n,match", [(1.5, 2, "explore_eps"), (True, 2, "explore_eps"), (0.1, 0, "num_envs")])
def test_bad_episode_switch_settings_are_named(eps, n, match):
    with pytest.raises(ValueError, match=match):
        EpisodeSeededSwitch(_Fixed(), eps, n)
