# @package _global_
# Sized for one agent on 2 CPU cores in about an hour. Versus `paper` it keeps the networks
# (512, 512), lr, gamma, target noise and actor delay, and changes only the budget:
#   batch 1024 -> 256     an update costs ~17-25 ms instead of ~50-85 ms (benchmarks/train_step.py)
#   utd 1 -> 0.25         one update per 4 env steps: 80k frames -> 20k updates
#   frames 900k -> 80k    ~360 episodes of ~220 steps
#   buffer 1e6 -> 2e5     holds the whole run (~680 MB of memmap)
# Measured: this recipe with these settings drove the raw orchard env (no perception, map or shield;
# tests/orchard_standin.py) at 20-29 frames/s on the shared 2-core box, i.e. 46-67 min for 80k frames.
# The full pipeline adds its own per-step cost: measure it and scale train.total_frames to fit the hour.
model:
  num_cells: [512, 512]
train:
  total_episodes: 1500
  total_frames: 80000
  init_random_frames: 5000
  frames_per_batch: 1000
  utd_ratio: 0.25
optim:
  batch_size: 256
  lr: 1.0e-3
  gamma: 0.99
buffer:
  size: 200000
env:
  max_steps: 600
eval:
  interval_frames: 10000
  episodes: 10
checkpoint:
  interval_frames: 20000
