"""AE-TD3 = torchrl's ``TD3Loss`` + a decaying BC term on expert data (paper section 2.6).

    L_actor = L_RL(online batch) + lambda_t * L_BC(expert batch)

``AETD3Loss`` subclasses ``TD3Loss`` and adds a :class:`DecayingBCLoss` built on the *same* actor
module, so both hold the same ``nn.Parameter`` objects. Nothing else changes: the critic loss,
target smoothing (noise 0.2 clipped at 0.5), twin critics, ``SoftUpdate`` (which finds
``target_actor_network_params``/``target_qvalue_network_params`` exactly as for TD3) and the delayed
actor update of the TD3 recipe all work unchanged.

How the expert batch is passed:

* nested in the online batch under the ``expert`` key (``_AcceptedKeys.expert``)::

      batch.set("expert", expert_batch)      # same batch size as the online batch
      loss_td = loss(batch)                  # or loss.actor_loss(batch)

* or, when the two batches differ in size, as a second argument: ``loss.actor_loss(batch, expert)``.

``t`` of lambda_t lives in ``loss.bc.step_count``; call ``loss.bc.step()`` after each actor step.

``q_normalize=True`` (a deviation from the paper, off by default here; the recipe's ``algo.q_normalize``) divides
L_RL by the batch's mean |Q| (detached), as TD3+BC does (Fujimoto & Gu 2021): the RL term stays O(1) while the
returns grow to ~100, so lambda_t keeps its meaning instead of being swamped by the critic's scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import TD3Loss

from pushavoid_trl.objectives.bc import DecayingBCLoss

__all__ = ["AETD3Loss"]


class AETD3Loss(TD3Loss):
    """TD3 whose actor loss adds ``lambda_t * L_BC`` on an expert batch.

    Args:
        actor_network, qvalue_network: as for :class:`torchrl.objectives.TD3Loss`.

    Keyword Args:
        lambda_0, decay: the BC weight schedule lambda_t = lambda_0 * exp(-decay * t).
        q_normalize: divide L_RL by the batch's mean |Q| (TD3+BC's scale; see the module docstring).
        **td3_kwargs: forwarded to ``TD3Loss`` (``action_spec``, ``policy_noise``, ``noise_clip``,
            ``num_qvalue_nets``, ``loss_function``, ...).

    Extra output keys (detached, for logs; ``loss_actor`` already contains the BC term, so none
    of them starts with ``loss_`` and summing every ``loss_*`` entry stays correct):
    ``actor_rl`` (L_RL), ``bc_weighted`` (lambda_t * L_BC), ``bc_error`` (L_BC), ``lambda_bc``.
    """

    @dataclass
    class _AcceptedKeys(TD3Loss._AcceptedKeys):
        """TD3's keys plus ``expert``: where the expert batch is nested in the input."""

        expert: NestedKey = "expert"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = [*TD3Loss.out_keys, "actor_rl", "bc_weighted", "bc_error", "lambda_bc"]

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        *,
        lambda_0: float = 1.0,
        decay: float = 0.0,
        q_normalize: bool = False,
        bc_criterion: str = "l2",
        bc_temperature: float = 0.1,
        bc_gripper_weight: float = 1.0,
        **td3_kwargs,
    ) -> None:
        super().__init__(actor_network, qvalue_network, **td3_kwargs)
        self.q_normalize = bool(q_normalize)
        self.bc = DecayingBCLoss(actor_network, lambda_0=lambda_0, decay=decay, reduction=self.reduction,
                                 criterion=bc_criterion, temperature=bc_temperature,
                                 gripper_weight=bc_gripper_weight)
        self.bc.set_keys(
            action=self.tensor_keys.action,
            prediction=self.tensor_keys.action,
            observation=actor_network.in_keys[0],
        )

    def actor_loss(
        self, tensordict: TensorDictBase, expert: TensorDictBase | None = None
    ) -> tuple[torch.Tensor, dict]:
        """TD3's actor loss on ``tensordict`` plus the weighted BC term on the expert batch."""
        if expert is None:
            expert = tensordict.get(self.tensor_keys.expert, default=None)
            if expert is None:
                raise KeyError(
                    f"AETD3Loss needs an expert batch: nest it under {self.tensor_keys.expert!r} "
                    "in the input or pass it as actor_loss(batch, expert)"
                )
        loss_rl, metadata = super().actor_loss(tensordict)
        if self.q_normalize:
            loss_rl = loss_rl / metadata["state_action_value_actor"][0].abs().mean().clamp_min(1e-6)
        bc_td = self.bc(expert)
        loss_bc = bc_td.get("loss_bc")
        metadata.update(
            actor_rl=loss_rl.detach(),
            bc_weighted=loss_bc.detach(),
            bc_error=bc_td.get("bc_error"),
            lambda_bc=bc_td.get("lambda_bc"),
        )
        return loss_rl + loss_bc, metadata
