# @package _global_
# A few hundred frames with tiny networks: proves the loop runs end to end (tests use it).
model:
  num_cells: [32, 32]
train:
  total_episodes: -1
  total_frames: 200
  init_random_frames: 50
  frames_per_batch: 50
  utd_ratio: 0.5
optim:
  batch_size: 32
buffer:
  size: 1000
  storage: memmap
eval:
  interval_frames: 100
  episodes: 2
checkpoint:
  interval_frames: 100
