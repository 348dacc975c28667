"""DAgger's data-collection policy: the learner drives, the privileged expert labels every state it visits.

Behaviour cloning on expert trajectories alone sees only the states the expert visits; a cloned actor that
drifts off them meets states with no label and compounds its error (Ross et al., 2011). DAgger rolls out the
mixture ``pi_i = beta * expert + (1 - beta) * learner`` and labels each visited state with what the expert
would do there, so the next BC round is trained on the learner's own state distribution.

The expert runs at every step (its waypoint tracking is closed-loop on the TCP, the fruit and the phase, so it
keeps a valid label however the learner moved the arm); ``expert_share`` (beta) of the steps, drawn per step
from a seeded generator, execute its action, the rest execute the learner's. Neither torchrl nor tensordict
ships a DAgger mixture policy, hence this module.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["ExpertLabelledPolicy"]


class ExpertLabelledPolicy(TensorDictModuleBase):
    """Execute the learner's action (or, with probability ``expert_share``, the expert's) and keep the
    expert's as the label.

    Args:
        expert: writes its preference vector at ``label_key`` (e.g. ``PushAndGraspExpert(env,
            action_key="expert_index", pref_key="expert_action")``).
        learner: the actor being trained; writes its preference vector at ``action_key``.

    Keyword Args:
        expert_share: beta in [0, 1], the share of steps that execute the expert's action.
        seed: seeds the per-step choice, so a collection is reproducible from its config.
        action_key: what the env executes. Defaults to ``"action"``.
        label_key: the expert's action, the BC target. Defaults to ``"expert_action"``.
        executed_key: bool, True where the expert's action was executed. Defaults to ``"expert_executed"``.
    """

    def __init__(
        self,
        expert: TensorDictModuleBase,
        learner: TensorDictModuleBase,
        *,
        expert_share: float,
        seed: int,
        action_key: NestedKey = "action",
        label_key: NestedKey = "expert_action",
        executed_key: NestedKey = "expert_executed",
    ) -> None:
        super().__init__()
        if not 0.0 <= float(expert_share) <= 1.0:
            raise ValueError(f"expert_share must lie in [0, 1], got {expert_share!r}")
        self.expert, self.learner = expert, learner
        self.expert_share = float(expert_share)
        self.action_key, self.label_key, self.executed_key = action_key, label_key, executed_key
        self.generator = torch.Generator().manual_seed(int(seed))
        self.in_keys = list(dict.fromkeys([*expert.in_keys, *learner.in_keys]))
        self.out_keys = [action_key, label_key, executed_key]

    def manual_seed(self, seed: int) -> None:
        """Restart the per-step draws from ``seed``, and a seeded learner's (one with ``manual_seed``: the random
        perturbation of a noise-injected collection) from ``seed + 1``, so that a resumed collection draws the
        same steps."""
        self.generator.manual_seed(int(seed))
        if callable(getattr(self.learner, "manual_seed", None)):
            self.learner.manual_seed(int(seed) + 1)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        self.expert(td)
        self.learner(td)
        label = td.get(self.label_key)
        executed = torch.rand(td.batch_size, generator=self.generator) < self.expert_share
        action = td.get(self.action_key)
        td.set(self.action_key, torch.where(executed.unsqueeze(-1), label.to(action.dtype), action))
        td.set(self.executed_key, executed)
        return td
