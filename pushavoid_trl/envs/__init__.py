"""Environments: the composer orchard and its TorchRL wrapper."""
from pushavoid_trl.envs.torchrl_env import OrchardEnv, make_orchard_env

__all__ = ["OrchardEnv", "make_orchard_env"]
