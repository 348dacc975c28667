# DDPG baseline on the preference vector, executed by argmax (no shield).
name: ddpg
shield: false
action_space: continuous
loss_function: l2
exploration:
  kind: ou
  sigma_init: 0.2
  sigma_end: 0.2
  annealing_frames: 1
