type: single          # torchrl Collector in this process
num_workers: 1
envs_per_worker: 1    # > 1: a ParallelEnv of this many envs
