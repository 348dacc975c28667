"""Behaviour cloning with a decaying weight: the BC half of AE-TD3 (paper section 2.6).

    L_BC     = E_(o, a*) ~ expert || pi(o) - a* ||^2        (squared L2 summed over the 8 preferences)
    lambda_t = lambda_0 * exp(-k t)                          (t = optimisation steps taken so far)

Why not torchrl's ``BCLoss``: in 0.15 it reads the actor's prediction from the same key as the expert
action, its MSE averages over the action dimensions (the paper's norm sums them), and it has no
weight schedule. ``TD3BCLoss`` weights the RL term by alpha/|Q| and clones the *online* batch, while
the paper clones a separate expert batch with an exponentially decaying weight. So the BC term is
written here, and AE-TD3 reuses torchrl's ``TD3Loss`` for everything else (see ``ae_td3.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

__all__ = ["DecayingBCLoss"]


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
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the expert batch.

        Attributes:
            action: the expert's action (the target). Defaults to ``"action"``.
            observation: the expert observation fed to the actor (its first input; any further actor input
                is read from the batch under its own key). Defaults to ``"observation"``.
            prediction: where the actor writes its action. Defaults to ``"action"``.
        """

        action: NestedKey = "action"
        observation: NestedKey = "observation"
        prediction: NestedKey = "action"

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
    ) -> None:
        if not lambda_0 >= 0:
            raise ValueError(f"algo.bc.lambda_0 must be >= 0, got {lambda_0}")
        if not decay >= 0:
            raise ValueError(f"algo.bc.decay must be >= 0, got {decay}")
        super().__init__()
        self.reduction = "mean" if reduction is None else reduction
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
        err = (pred - expert_action.to(pred.dtype)).pow(2).sum(-1)
        return self._reduce_loss(err)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        err = self.bc_error(tensordict)
        lam = self.lambda_t
        return TensorDict(loss_bc=lam * err, lambda_bc=lam.detach(), bc_error=err.detach())
