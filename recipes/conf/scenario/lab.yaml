# the paper's four lab families, one drawn per episode from the env's seeded random state
# (pushavoid_trl.envs.orchard.scenarios.MIXTURES): train on the distribution make_run evaluates
name: lab
