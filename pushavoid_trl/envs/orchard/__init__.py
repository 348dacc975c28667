"""The orchard world: dm_control composer entities, the HarvestTask and its scenarios."""
from pushavoid_trl.envs.orchard.scenarios import LAB_SCENARIOS, MIXTURES, SCENARIOS, SCENE_SOURCES, sample_scene
from pushavoid_trl.envs.orchard.task import PHASES, HarvestTask, RewardConfig

__all__ = ["HarvestTask", "RewardConfig", "PHASES", "SCENARIOS", "LAB_SCENARIOS", "MIXTURES", "SCENE_SOURCES",
           "sample_scene"]
