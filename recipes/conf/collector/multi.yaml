type: multi           # torchrl MultiSyncCollector, one process per worker
num_workers: 2
envs_per_worker: 1    # > 1: each worker steps this many envs batched in its process
