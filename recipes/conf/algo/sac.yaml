# SAC baseline on the preference vector, executed by argmax (no shield).
name: sac
shield: false
action_space: continuous
loss_function: l2
alpha_init: 1.0
alpha_lr: 3.0e-4
