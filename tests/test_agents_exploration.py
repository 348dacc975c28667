"""PrimitiveSwitch: the executed primitive differs from the greedy one on a controlled share of steps."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from pushavoid_trl.modules.exploration import PrimitiveSwitch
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
