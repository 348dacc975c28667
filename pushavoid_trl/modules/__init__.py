"""Actor / critic builders, policies and exploration."""

from pushavoid_trl.modules.policy import load_policy

__all__ = ["load_policy"]
