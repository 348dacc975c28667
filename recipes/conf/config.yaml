# recipes/train.py config. Every key is declared here or in a group file: Hydra's struct mode then
# rejects an override of a key that does not exist ("Could not override 'x'"), naming it.
defaults:
  - _self_
  - algo: ae_td3
  - env: orchard
  - scenario: random
  - preset: cpu
  - collector: single

seed: 0                 # every random choice derives from it (torch, numpy, python, envs, buffers)
device: cpu
num_threads: 0          # torch intra-op threads (0: torch's default)
resume: false           # continue from <run_dir>/checkpoints/latest
run_dir: runs/${algo.name}_${scenario.name}_s${seed}
progress: true          # tqdm bar

model:                  # all MLPs (actor, critics, DQN's Q-net); paper: (512, 512) ReLU
  num_cells: [512, 512]
  activation: relu

train:
  total_episodes: 1500  # stop after this many training episodes ...
  total_frames: 900000  # ... or this many frames, whichever comes first
  init_random_frames: 5000
  frames_per_batch: 1000
  utd_ratio: 1.0        # gradient updates per collected frame

optim:
  batch_size: 1024
  lr: 1.0e-3
  weight_decay: 0.0
  gamma: 0.99
  tau: 0.005
  scheduler:            # ReduceLROnPlateau, stepped on the eval success rate
    factor: 0.5
    patience: 5
    min_lr: 1.0e-5

buffer:
  size: 1000000
  storage: memmap       # memmap | tensor
  scratch_dir: null     # where the memmap lives (null: a temp folder)
  exclude: []           # extra subtrees to drop, on top of pushavoid_trl.pipeline.REPLAY_EXCLUDED_KEYS

eval:
  interval_frames: 20000
  episodes: 10
  seed_offset: 1000003  # held-out seeds: seed + seed_offset + i
  keep_best: false      # true: also write best_actor.pt, the best (success, return) of every eval, the start included

checkpoint:
  interval_frames: 50000
  keep: 2

logger:
  backend: csv          # csv | tensorboard | none
  exp_name: ${algo.name}

hydra:
  run:
    dir: ${run_dir}
  job:
    chdir: false
