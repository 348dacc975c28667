# @package _global_
# Table 1 exactly: batch 1024, buffer 1e6, lr 1e-3, gamma 0.99, 1500 episodes, 600 steps max,
# one gradient update per environment step (the algo files hold noise 0.2 / clip 0.5 / delay 2).
# A GPU budget: about 900k updates at batch 1024.
model:
  num_cells: [512, 512]
train:
  total_episodes: 1500
  total_frames: 900000      # 1500 x 600, an upper bound; episodes stop it first
  init_random_frames: 10000
  frames_per_batch: 600
  utd_ratio: 1.0
optim:
  batch_size: 1024
  lr: 1.0e-3
  gamma: 0.99
buffer:
  size: 1000000
env:
  max_steps: 600
eval:
  interval_frames: 30000
  episodes: 20
checkpoint:
  interval_frames: 60000
