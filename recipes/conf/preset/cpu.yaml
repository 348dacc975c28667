# @package _global_
# Sized for one agent on 2 CPU cores in about an hour. Versus `paper` it keeps the networks
# (512, 512), lr, gamma, target noise and actor delay, and changes only the budget:
#   batch 1024 -> 256      an update costs ~20-28 ms instead of ~60-90 ms on 2 cores (benchmarks/train_step.py)
#   utd 1 -> 0.25          one update per 4 env steps: 120k frames -> 30k updates, ~12-15 min
#   frames 900k -> 120k    ~550 episodes of ~220 steps; the raw orchard env steps in ~12 ms, so
#                          with perception, map and shield (~20-25 ms/step) collection takes ~45 min
#   buffer 1e6 -> 2e5      holds the whole run (~680 MB of memmap)
# Measure the full pipeline's steps/s first and scale train.total_frames to fit the hour.
model:
  num_cells: [512, 512]
train:
  total_episodes: 1500
  total_frames: 120000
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
  interval_frames: 12000
  episodes: 10
checkpoint:
  interval_frames: 20000
