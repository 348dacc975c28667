"""pushavoid_trl: avoid the rigid, push through the soft (TorchRL pipeline)."""
from __future__ import annotations

from typing import Any

__all__ = ["make_env"]


def make_env(scenario: str = "random", seed: int = 0, **overrides: Any):
    """The orchard env with the perception transforms (see :func:`pushavoid_trl.pipeline.make_env`).

    Imported lazily so that ``import pushavoid_trl`` stays light and free of import cycles."""
    from pushavoid_trl.pipeline import make_env as _make_env

    return _make_env(scenario, seed, **overrides)
