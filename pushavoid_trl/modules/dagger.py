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

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["ExpertLabelledPolicy", "HandoverPolicy", "TriggeredHandoverPolicy", "check_handover"]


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


def check_handover(handover) -> tuple[int, int]:
    """``(low, high)``, the range a hand-over step is drawn from; anything but two ints with ``0 <= low <= high``
    is named (the recipe's config check and :class:`HandoverPolicy` share this)."""
    pair = tuple(handover) if isinstance(handover, Sequence) and not isinstance(handover, str) else ()
    if not (len(pair) == 2 and all(isinstance(x, int) and not isinstance(x, bool) for x in pair)
            and 0 <= pair[0] <= pair[1]):
        raise ValueError(f"handover must be [low, high], two ints with 0 <= low <= high (the step the expert takes "
                         f"over at), got {handover!r}")
    return pair


class HandoverPolicy(TensorDictModuleBase):
    """The learner drives for the first ``k`` steps of an episode, then the expert takes over, plans afresh from
    the state the learner left, and drives to the end; only the expert's steps are its demonstrations.

    Why: learner-driven DAgger labelled the learner's states with a waypoint follower whose hidden state (waypoint
    index, stall counters) the learner had made stale (docs/agents.md, "Session 4"). An expert that takes over
    plans from the current pose, so each of its labels is the action it executes from a state the learner drove
    to, and BC sees how to recover from the learner's own drift. ``k`` is drawn per episode, uniformly in
    ``[low, high]``, from a generator that :meth:`manual_seed` restarts, so a collection is reproducible.

    Args:
        expert: a :class:`~pushavoid_trl.modules.expert.PushAndGraspExpert` writing its preference vector at
            ``label_key``; with its lookahead on, it rehearses its variants from the hand-over state (the scene
            and the primitives executed so far replayed on its camera-less copy, ``replay_history``).
        learner: the actor; writes its preference vector at ``action_key``.

    Keyword Args:
        handover: ``(low, high)``, the range of ``k``, ints with ``0 <= low <= high``.
        seed: seeds the draw of ``k``.
        action_key, label_key, executed_key: as for :class:`ExpertLabelledPolicy`; before the hand-over the label
            is the learner's own action and ``executed_key`` is False (such steps are not demonstrations).
    """

    def __init__(
        self,
        expert: TensorDictModuleBase,
        learner: TensorDictModuleBase,
        *,
        handover: tuple[int, int],
        seed: int,
        action_key: NestedKey = "action",
        label_key: NestedKey = "expert_action",
        executed_key: NestedKey = "expert_executed",
    ) -> None:
        super().__init__()
        self.low, self.high = check_handover(handover)
        self.expert, self.learner = expert, learner
        self.action_key, self.label_key, self.executed_key = action_key, label_key, executed_key
        self.generator = torch.Generator()
        self.in_keys = list(dict.fromkeys([*expert.in_keys, *learner.in_keys]))
        self.out_keys = [action_key, label_key, executed_key]
        self.manual_seed(seed)

    def manual_seed(self, seed: int) -> None:
        """A new episode: draw its hand-over step from ``seed``."""
        self.generator.manual_seed(int(seed))
        self.handover_step = int(torch.randint(self.low, self.high + 1, (), generator=self.generator))
        self._t = 0

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_size.numel() != 1:
            raise ValueError(f"HandoverPolicy drives one env; got batch size {tuple(td.batch_size)}")
        if self._t < self.handover_step:
            self.learner(td)
            td.set(self.label_key, td.get(self.action_key).clone())
            executed = False
        else:
            if self._t == self.handover_step:
                self.expert.start_over()  # plan from here, as at an episode's first step
            self.expert(td)
            td.set(self.action_key, td.get(self.label_key).clone())  # float32, as the learner's
            executed = True
        self._t += 1
        td.set(self.executed_key, torch.full(td.batch_size, executed, dtype=torch.bool))
        return td


class TriggeredHandoverPolicy(HandoverPolicy):
    """The learner drives until ``trigger_key`` first reads true in an episode (e.g. ``("info", "entrapment")``: a
    branch in the finger cage), then the expert takes over from that state, plans afresh and drives to the end.

    Why: a teacher that acts on the event a signal reports. A sensor of the cage gave BC nothing to learn from
    teachers whose choices ignore it (docs/agents.md, "Session 23"); an expert that takes over exactly when a
    branch enters the cage shows what to do then. The trigger replaces :class:`HandoverPolicy`'s drawn step;
    :meth:`manual_seed` starts an episode with no hand-over yet. Keyword arguments are
    :class:`HandoverPolicy`'s, less ``handover`` and ``seed``.
    """

    def __init__(self, expert: TensorDictModuleBase, learner: TensorDictModuleBase, *, trigger_key: NestedKey,
                 **keys: NestedKey) -> None:
        super().__init__(expert, learner, handover=(0, 0), seed=0, **keys)  # its manual_seed: no hand-over yet
        self.trigger_key = trigger_key
        self.in_keys = [*self.in_keys, trigger_key]

    def manual_seed(self, seed: int) -> None:
        """A new episode: the learner drives until the trigger fires (``seed`` draws nothing)."""
        super().manual_seed(seed)
        self.handover_step = float("inf")

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if self.handover_step == float("inf"):
            trigger = td.get(self.trigger_key, None)
            if trigger is None:
                raise KeyError(f"TriggeredHandoverPolicy: the step's input has no {self.trigger_key!r}")
            if bool(trigger.any()):
                self.handover_step = self._t
        return super().forward(td)

