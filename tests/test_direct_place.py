"""DirectPlace: in the Placing phase the held fruit backs out toward the arm's base, goes straight to the bin's
release point and is let go; every other step is the policy's; each env keeps its own plan, a new episode drops
it, and a place that runs too long hands control back."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from pushavoid_trl.envs.orchard.entities import BIN_HALF
from pushavoid_trl.envs.orchard.task import BIN_POS
from pushavoid_trl.kinematics import PRIMITIVE_NAMES
from pushavoid_trl.modules.direct_place import PLACING_SLOT, DirectPlace, direct_place_waypoints
from pushavoid_trl.modules.expert import PLACE_HEIGHTS, ExpertConfig
from pushavoid_trl.transforms.perception import PROPRIO_DIM, PROPRIO_SLOTS

P = {name: i for i, name in enumerate(PRIMITIVE_NAMES)}


class _Closes(TensorDictModuleBase):
    """Always prefers 'close' (so any other argmax is the wrapper's)."""

    in_keys, out_keys = ["proprio"], ["action"]

    def forward(self, td):
        td.set("action", torch.nn.functional.one_hot(torch.full(td.batch_size, P["close"]), 8).float() * 2 - 1)
        return td


def _step(place: DirectPlace, tcp: list[list[float]], placing: list[bool], init: bool = False) -> list[str]:
    n = len(tcp)
    proprio = torch.zeros(n, PROPRIO_DIM)
    proprio[:, PROPRIO_SLOTS["ee_pos"]] = torch.tensor(tcp)
    proprio[:, PROPRIO_SLOTS["phase"].start + PLACING_SLOT] = torch.tensor(placing, dtype=torch.float32)
    td = TensorDict(proprio=proprio, is_init=torch.full((n, 1), init), batch_size=[n])
    return [PRIMITIVE_NAMES[i] for i in place(td)["action"].argmax(-1).tolist()]


def test_a_placing_env_backs_out_toward_the_base_then_heads_for_the_bin_and_opens():
    place = DirectPlace(_Closes())
    grasp = [0.6, 0.0, 0.9]  # in front of the base along +x
    assert _step(place, [grasp, grasp], [True, False], init=True) == ["-x", "close"]  # the other env is the policy's
    clear, release = direct_place_waypoints(np.array(grasp), place.back, place.margin)
    assert np.allclose(clear, [0.6 - ExpertConfig().place_back, 0.0, 0.9])
    assert _step(place, [clear.tolist(), grasp], [True, False]) == ["-y", "close"]  # the bin lies at -y, the largest
    assert _step(place, [release.tolist(), grasp], [True, False]) == ["open", "close"]


def test_the_release_point_lies_inside_the_bin_by_the_margin_at_a_clamped_height():
    for tcp in ([0.6, 0.3, 1.2], [-0.2, -0.9, 0.1], [0.35, -0.55, 0.5]):
        release = direct_place_waypoints(np.array(tcp), 0.2, 0.09)[1]
        rel = release - BIN_POS
        assert (np.abs(rel[:2]) <= np.array(BIN_HALF[:2]) - 0.09 + 1e-12).all()
        assert PLACE_HEIGHTS[0] <= rel[2] <= PLACE_HEIGHTS[1]


def test_a_new_episode_drops_the_plan_and_a_long_place_hands_back_to_the_policy():
    place = DirectPlace(_Closes(), max_steps=2)
    grasp = [0.6, 0.0, 0.9]
    assert _step(place, [grasp], [True], init=True) == ["-x"]
    assert _step(place, [grasp], [True]) == ["-x"]
    assert _step(place, [grasp], [True]) == ["close"]  # max_steps spent: the policy drives
    assert _step(place, [[0.0, 0.6, 0.9]], [True], init=True) == ["-y"]  # a new episode plans afresh, from its TCP
    assert place.places == 2


@pytest.mark.parametrize("kwargs,name", [({"back": -0.1}, "back"), ({"margin": float("nan")}, "margin"),
                                         ({"max_steps": 0}, "max_steps"), ({"tol": "1 cm"}, "tol")])
def test_a_bad_direct_place_argument_is_named(kwargs, name):
    with pytest.raises(ValueError, match=name):
        DirectPlace(_Closes(), **kwargs)
