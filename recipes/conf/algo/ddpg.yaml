# DDPG baseline on the preference vector, executed by argmax (no shield).
name: ddpg
shield: ${algorithm:${algo.name},shielded}           # from the registry (pushavoid_trl.algorithms)
action_space: ${algorithm:${algo.name},action_space}  # continuous | discrete
loss_function: l2
exploration:
  kind: ou
  sigma_init: 0.2
  sigma_end: 0.2
  annealing_frames: 1
