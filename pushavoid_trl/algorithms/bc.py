"""BC alone: AE-TD3's actor after its BC pre-training, with no online phase (the ladder's second rung).

Same network, same demos, same pre-training steps and seed as ``ae_td3``, so ``algo=bc`` is exactly the actor
AE-TD3 starts its online phase from; evaluated behind the shield as AE-TD3 is. It separates what imitation gives
from what the RL term adds (docs/agents.md, "The ladder").
"""
from __future__ import annotations

from dataclasses import replace

from pushavoid_trl.algorithms import ae_td3

ALGORITHM = replace(ae_td3.ALGORITHM, name="bc", online=False)
