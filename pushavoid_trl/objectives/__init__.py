"""Losses: the decaying BC term and AE-TD3 (TD3Loss + BC)."""

from pushavoid_trl.objectives.ae_td3 import AETD3Loss
from pushavoid_trl.objectives.bc import DecayingBCLoss

__all__ = ["AETD3Loss", "DecayingBCLoss"]
