"""Behaviour cloning with a decaying weight: the BC half of AE-TD3 (paper section 2.6).

    L_BC     = E_(o, a*) ~ expert || pi(o) - a* ||^2        (squared L2 summed over the 8 preferences)
    lambda_t = lambda_0 * exp(-k t)                          (t = optimisation steps taken so far)

``criterion="cross_entropy"`` (not in the paper) clones the *choice* instead of the vector: the actor's
preferences over the primitives feasible at that step (``action_mask``) are logits at ``temperature``, and the
target is the primitive the shield executed for the expert, the masked argmax of a*. What the shield acts on is
that argmax, while the L2 norm weighs every entry of the graded vector alike, so a small regression error
between the chosen +1 and a runner-up near 0.8 flips the executed primitive.

Why not torchrl's ``BCLoss``: in 0.15 it reads the actor's prediction from the same key as the expert
action, its MSE averages over the action dimensions (the paper's norm sums them), and it has no
weight schedule. ``TD3BCLoss`` weights the RL term by alpha/|Q| and clones the *online* batch, while
the paper clones a separate expert batch with an exponentially decaying weight. So the BC term is
written here, and AE-TD3 reuses torchrl's ``TD3Loss`` for everything else (see ``ae_td3.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from pushavoid_trl.kinematics import CLOSE, OPEN

__all__ = ["CRITERIA", "DecayingBCLoss", "masked_choice"]

CRITERIA = ("l2", "cross_entropy")


def masked_choice(pref: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The primitive the shield's masked argmax runs for preferences ``pref`` (..., 8) under ``mask`` (True =
    feasible; all masked: every primitive ranks). Ties go to the lowest index here; the shield breaks them by
    margin, which the expert's graded vectors (a unique +1) never need."""
    mask = mask.bool()
    mask = mask | ~mask.any(-1, keepdim=True)
    return pref.masked_fill(~mask, -torch.inf).argmax(-1)


class DecayingBCLoss(LossModule):
    """``lambda_t * E||pi(o) - a_expert||^2`` on an expert batch; ``t`` is a checkpointed buffer.

    ``t`` advances only through :meth:`step` (call it once per actor optimiser step, like
    ``SoftUpdate.step()``), so evaluating the loss twice does not decay the weight twice.

    Output keys: ``loss_bc`` (the weighted, differentiable term), ``lambda_bc`` (the weight used)
    and ``bc_error`` (the unweighted L_BC, detached, for logs).

    Args:
        actor_network: the deterministic actor; it reads the observation and writes its action at
            the ``prediction`` key.

    Keyword Args:
        lambda_0: initial weight (config ``algo.bc.lambda_0``); must be >= 0.
        decay: decay rate k per optimisation step (config ``algo.bc.decay``); must be >= 0.
        reduction: ``"mean"`` (default) | ``"sum"`` | ``"none"`` over the batch.
        criterion: ``"l2"`` (default, the paper's) | ``"cross_entropy"`` (config ``algo.bc.criterion``).
        temperature: the logits' scale for ``"cross_entropy"``, ``pi(o) / temperature`` (config
            ``algo.bc.temperature``); must be > 0. A tanh actor's preferences lie in [-1, 1], so 0.1 lets the
            executed primitive's probability approach 1.
        gripper_weight: the weight of the steps where the expert commands the gripper ('open', 'close'; config
            ``algo.bc.gripper_weight``, default 1: every step alike). They are under 3% of the demo steps, and
            when the fingers open decides whether a pushed branch ends up in the cage.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the expert batch.

        Attributes:
            action: the expert's action (the target). Defaults to ``"action"``.
            observation: the expert observation fed to the actor (its first input; any further actor input
                is read from the batch under its own key). Defaults to ``"observation"``.
            prediction: where the actor writes its action. Defaults to ``"action"``.
            action_mask: the feasible primitives (bool, ``(..., 8)``), read by ``criterion="cross_entropy"``
                only. Defaults to ``"action_mask"``.
        """

        action: NestedKey = "action"
        observation: NestedKey = "observation"
        prediction: NestedKey = "action"
        action_mask: NestedKey = "action_mask"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_bc", "lambda_bc", "bc_error"]

    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        *,
        lambda_0: float = 1.0,
        decay: float = 0.0,
        reduction: str | None = None,
        criterion: str = "l2",
        temperature: float = 0.1,
        gripper_weight: float = 1.0,
    ) -> None:
        if criterion not in CRITERIA:
            raise ValueError(f"algo.bc.criterion must be one of {CRITERIA}, got {criterion!r}")
        if not (isinstance(temperature, (int, float)) and not isinstance(temperature, bool) and temperature > 0
                and math.isfinite(temperature)):
            raise ValueError(f"algo.bc.temperature must be a finite number > 0, got {temperature!r}")
        if not (isinstance(gripper_weight, (int, float)) and not isinstance(gripper_weight, bool)
                and math.isfinite(gripper_weight) and gripper_weight > 0):
            raise ValueError(f"algo.bc.gripper_weight must be a finite number > 0, got {gripper_weight!r}")
        if not lambda_0 >= 0:
            raise ValueError(f"algo.bc.lambda_0 must be >= 0, got {lambda_0}")
        if not decay >= 0:
            raise ValueError(f"algo.bc.decay must be >= 0, got {decay}")
        super().__init__()
        self.reduction = "mean" if reduction is None else reduction
        self.criterion, self.temperature = criterion, float(temperature)
        self.gripper_weight = float(gripper_weight)
        # The same nn.Parameter objects as the module passed in: a TD3Loss built on the same
        # actor therefore shares them, and one optimiser step moves both.
        self.convert_to_functional(actor_network, "actor_network")
        self.register_buffer("lambda_0", torch.tensor(float(lambda_0)))
        self.register_buffer("decay", torch.tensor(float(decay)))
        self.register_buffer("step_count", torch.zeros((), dtype=torch.long))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.observation, self.tensor_keys.action]

    @property
    def lambda_t(self) -> torch.Tensor:
        """Current weight lambda_0 * exp(-k t)."""
        return self.lambda_0 * torch.exp(-self.decay * self.step_count.to(self.decay.dtype))

    def step(self, n: int = 1) -> None:
        """Advance the optimisation step counter t by ``n``."""
        self.step_count += int(n)

    def bc_error(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Unweighted, differentiable L_BC on an expert batch (also what BC pre-training minimises)."""
        expert_action = tensordict.get(self.tensor_keys.action)
        obs = tensordict.get(self.tensor_keys.observation)
        actor_td = TensorDict(
            {self.actor_network.in_keys[0]: obs},
            batch_size=tensordict.batch_size,
            device=tensordict.device,
        )
        for key in self.actor_network.in_keys[1:]:  # further actor inputs (e.g. ``previous_primitive``), as stored
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(f"DecayingBCLoss: the expert batch lacks {key!r}, which the actor reads")
            actor_td.set(key, value)
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            actor_td = self.actor_network(actor_td)
        pred = actor_td.get(self.tensor_keys.prediction)
        if self.criterion == "l2":
            err = (pred - expert_action.to(pred.dtype)).pow(2).sum(-1)
        else:
            mask = tensordict.get(self.tensor_keys.action_mask, None)
            if mask is None:
                raise KeyError(f"DecayingBCLoss(criterion='cross_entropy'): the expert batch lacks "
                               f"{self.tensor_keys.action_mask!r}, the feasible primitives it ranks among")
            if mask.shape != pred.shape:
                raise ValueError(f"DecayingBCLoss: {self.tensor_keys.action_mask!r} has shape {tuple(mask.shape)}, "
                                 f"expected the prediction's {tuple(pred.shape)}")
            target = masked_choice(expert_action.to(pred.dtype), mask)
            mask = mask.bool() | ~mask.bool().any(-1, keepdim=True)  # all masked: the shield's fallback ranks them all
            logits = pred.div(self.temperature).masked_fill(~mask, -torch.inf)
            err = torch.nn.functional.cross_entropy(logits, target, reduction="none")
        if self.gripper_weight != 1.0:  # the expert's own choice (its unique +1) is a gripper command
            choice = expert_action.argmax(-1)
            gripper = (choice == OPEN) | (choice == CLOSE)
            err = err * torch.where(gripper, self.gripper_weight, 1.0).to(err.dtype)
        return self._reduce_loss(err)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        err = self.bc_error(tensordict)
        lam = self.lambda_t
        return TensorDict(loss_bc=lam * err, lambda_bc=lam.detach(), bc_error=err.detach())
