"""Environments: the composer orchard and its TorchRL wrapper."""
from pushavoid_trl.envs.torchrl_env import OrchardEnv, make_orchard_env, orchard_base

__all__ = ["OrchardEnv", "make_orchard_env", "orchard_base"]
