# @package _global_
# Sized for one agent on 2 CPU cores in about an hour. Versus `paper` it keeps the networks
# (512, 512), lr, gamma, noise and delay, and changes only the budget:
#   batch 1024 -> 256       (an update costs ~28 ms instead of ~89 ms on 2 cores)
#   utd 1 -> 0.25           (one update per 4 env steps: 150k frames -> 37.5k updates, ~20 min)
#   frames 900k -> 150k     (~680 episodes of ~220 steps; the env's own cost takes the rest)
#   buffer 1e6 -> 2e5       (holds the whole run; 680 MB of memmap)
# Measure the real env's steps/s first and shrink train.total_frames if it does not fit.
model:
  num_cells: [512, 512]
train:
  total_episodes: 1500
  total_frames: 150000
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
  interval_frames: 15000
  episodes: 10
checkpoint:
  interval_frames: 25000
