# SAC baseline on the preference vector, executed by argmax (no shield).
name: sac
shield: ${algorithm:${algo.name},shielded}           # from the registry (pushavoid_trl.algorithms)
action_space: ${algorithm:${algo.name},action_space}  # continuous | discrete
loss_function: l2
alpha_init: 1.0
alpha_lr: 3.0e-4
