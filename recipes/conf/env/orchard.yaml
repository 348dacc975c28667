# The orchard pipeline (env + perception + shield). factory gets this node plus seed, scenario,
# shield and action_space, and returns a TorchRL EnvBase.
factory: pushavoid_trl.pipeline.make_env_from_config
max_steps: 600
success_key: [info, harvested]
collision_key: [info, episode_collision]  # rigid contact or severe entrapment at any step so far
camera_pitch_deg: 0.0  # the eye-in-hand camera's pitch down from the approach axis (0: the shipped mount, which
                       # sees none of the finger cage; 30: 37% of it, docs/perception.md). Demos and actors are
                       # tied to it: a demo folder or actor file seen with another pitch is refused or rebuilt for
kwargs: {}
