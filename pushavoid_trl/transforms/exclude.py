"""``ExcludeSubtrees``: torchrl's ``ExcludeTransform`` for whole sub-tensordicts (``"gaussians"``, ``"camera"``)."""
from __future__ import annotations

from torchrl.data import Composite
from torchrl.envs import ExcludeTransform


class ExcludeSubtrees(ExcludeTransform):
    """Drops whole subtrees from an env's outputs. torchrl's spec transform looks the excluded keys up among the
    spec's leaves only and raises for a sub-``Composite``, while its ``_call`` and ``_reset`` already drop the
    subtree (``TensorDict.exclude``); this spec transform deletes the sub-``Composite`` itself."""

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        obs = output_spec["full_observation_spec"]
        for key in self.excluded_keys:
            if key not in obs.keys(True):
                raise KeyError(f"ExcludeSubtrees: {key!r} is not among the env's observations")
            del obs[key]
        return output_spec
