# passed to the env factory as `scenario` (pushavoid_trl.envs.orchard.scenarios.SCENARIOS)
name: multi_flexible
