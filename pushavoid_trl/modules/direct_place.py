"""Direct place: once the gripper holds the fruit (the Placing phase), back it out of the canopy toward the arm's
base, carry it straight to the bin and open; the policy drives everything before.

Why: the cloned actor places the fruit as its demonstrator did until session 38, back along the approach, through
the pass waypoints, to a drop point over the bin's centre, and that path costs about 2 s of a 14 s harvest
(``benchmarks/time_floor.py``; docs/expert.md "Session 39"). The expert's ``place="direct"`` is the short path,
and this wrapper gives a learner the same path from its own proprioception, so that its self-imitation rollouts
(``recipes/collect_expert.py labels=learner direct_place=true``) show its own approach followed by the short
place. The learner has no approach axis, so the back-off runs along the horizontal direction from the arm's base
(the world origin) to the TCP, the axis ``HarvestTask.pregrasp_point`` sets the pre-grasp pose by. It reads only
``proprio`` (the TCP and the phase one-hot), and writes graded preference vectors (``expert.graded_preference``),
so the shield vets every move and runs the next-best one where the first is masked. A place that has not reached
the bin in ``max_steps`` hands control back to the policy.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from pushavoid_trl.envs.orchard.entities import BIN_HALF
from pushavoid_trl.kinematics import OPEN
from pushavoid_trl.modules.expert import ExpertConfig, graded_preference, greedy_primitive, release_point
from pushavoid_trl.modules.scripted import batch_rows, read_rows
from pushavoid_trl.transforms.perception import PROPRIO_SLOTS

__all__ = ["DirectPlace", "direct_place_waypoints"]

PLACING_SLOT = 3  # proprio's phase one-hot: Observation, Approach, Grasping, Placing


def direct_place_waypoints(tcp: np.ndarray, back: float, margin: float) -> list[np.ndarray]:
    """Where a direct place goes from ``tcp``: ``back`` toward the arm's base horizontally, then the bin's release
    point (``expert.release_point``)."""
    radial = np.array([tcp[0], tcp[1], 0.0])
    norm = float(np.linalg.norm(radial))
    clear = tcp - back * radial / norm if norm > 0 else tcp.copy()
    return [clear, release_point(clear, np.asarray(BIN_HALF), margin)]


def _positive(name: str, value, minimum: float = 0.0) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < minimum:
        raise ValueError(f"DirectPlace: {name} must be a finite number >= {minimum}, got {value!r}")
    return float(value)


class DirectPlace(TensorDictModuleBase):
    """Run ``policy`` on a batch of envs (or one); in an env in the Placing phase, replace its action by the direct
    place's: toward each waypoint of :func:`direct_place_waypoints` in turn, then 'open'.

    Args:
        policy: writes its preference vector (B, 8) at ``action_key``.

    Keyword Args:
        back, margin, tol: the expert's ``place_back``, ``place_margin`` and ``tol`` (``ExpertConfig``'s defaults).
        max_steps: the most steps of one place before the policy drives again (>= 1).
        proprio_key, init_key, action_key: the keys read and written.
    """

    def __init__(self, policy: TensorDictModuleBase, *, back: float = ExpertConfig.place_back,
                 margin: float = ExpertConfig.place_margin, tol: float = ExpertConfig.tol, max_steps: int = 200,
                 proprio_key: NestedKey = "proprio", init_key: NestedKey = "is_init",
                 action_key: NestedKey = "action") -> None:
        super().__init__()
        self.back, self.margin = _positive("back", back), _positive("margin", margin)
        self.tol = _positive("tol", tol)
        if not isinstance(max_steps, int) or isinstance(max_steps, bool) or max_steps < 1:
            raise ValueError(f"DirectPlace: max_steps must be an int >= 1, got {max_steps!r}")
        self.policy, self.max_steps = policy, max_steps
        self.proprio_key, self.init_key, self.action_key = proprio_key, init_key, action_key
        self.in_keys = list(dict.fromkeys([*policy.in_keys, proprio_key, init_key]))
        self.out_keys = list(dict.fromkeys([*policy.out_keys, action_key]))
        self._plans: list[list[np.ndarray] | None] = []  # None: not placing yet this episode
        self._steps: list[int] = []
        self.places = 0  # places begun (diagnostics)
        self.place_steps = 0

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        n = batch_rows(td, "DirectPlace")
        init = read_rows(td, self.init_key, n, "DirectPlace").any(-1)
        proprio = read_rows(td, self.proprio_key, n, "DirectPlace").double()
        if len(self._plans) != n:
            self._plans, self._steps = [None] * n, [0] * n
        self.policy(td)
        action = td.get(self.action_key)
        flat = action.reshape(n, -1).clone()
        tcp = proprio[:, PROPRIO_SLOTS["ee_pos"]].numpy()
        placing = proprio[:, PROPRIO_SLOTS["phase"]][:, PLACING_SLOT] > 0.5
        for i in range(n):
            if bool(init[i]):
                self._plans[i], self._steps[i] = None, 0
            if not bool(placing[i]):
                continue
            if self._plans[i] is None:
                self._plans[i] = direct_place_waypoints(tcp[i], self.back, self.margin)
                self.places += 1
            plan = self._plans[i]
            if self._steps[i] >= self.max_steps:
                continue
            self._steps[i] += 1
            self.place_steps += 1
            while plan and np.abs(plan[0] - tcp[i]).max() <= self.tol:
                plan.pop(0)
            if plan:
                err = plan[0] - tcp[i]
                flat[i] = graded_preference(greedy_primitive(err), err)
            else:
                flat[i] = graded_preference(OPEN, None)
        td.set(self.action_key, flat.reshape(action.shape).to(action.dtype))
        return td
