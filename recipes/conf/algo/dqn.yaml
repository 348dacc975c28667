# DQN baseline: Q-values over the 8 primitives, epsilon-greedy (no shield).
name: dqn
shield: ${algorithm:${algo.name},shielded}           # from the registry (pushavoid_trl.algorithms)
action_space: ${algorithm:${algo.name},action_space}  # continuous | discrete
use_action_mask: ${algo.shield}   # mask greedy and random picks when the env provides action_mask
loss_function: l2
double_dqn: false
exploration:
  eps_init: 1.0
  eps_end: 0.05
  annealing_frames: 100000
