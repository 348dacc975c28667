# TD3 baseline: no BC, no shield.
name: td3
shield: ${algorithm:${algo.name},shielded}           # from the registry (pushavoid_trl.algorithms)
action_space: ${algorithm:${algo.name},action_space}  # continuous | discrete
loss_function: l2
policy_noise: 0.2
noise_clip: 0.5
actor_delay: 2
exploration:
  kind: gaussian
  sigma_init: 0.1
  sigma_end: 0.1
  annealing_frames: 1
