type: ray             # torchrl RayCollector: one Ray actor per worker (pip install -e .[distributed])
num_workers: 2
envs_per_worker: 1    # > 1: each actor steps this many envs batched in its process
address: null         # null: a local Ray instance; "ray://host:10001" or "auto": an existing cluster
num_cpus_per_worker: 1
