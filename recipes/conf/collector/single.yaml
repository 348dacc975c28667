type: single          # torchrl Collector in this process
num_workers: 1
envs_per_worker: 1    # > 1: this many envs batched in one process (make_env num_envs)
