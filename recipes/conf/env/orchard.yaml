# The orchard pipeline (env + perception + shield). factory gets this node plus seed, scenario,
# shield and action_space, and returns a TorchRL EnvBase.
factory: pushavoid_trl.pipeline.make_env_from_config
max_steps: 600
success_key: [info, harvested]
collision_key: [info, episode_collision]  # rigid contact or severe entrapment at any step so far
kwargs: {}
