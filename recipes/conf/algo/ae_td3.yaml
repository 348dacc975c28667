# AE-TD3: TD3 + decaying BC on expert demos, with the action shield (paper section 2.6).
name: ae_td3
shield: ${algorithm:${algo.name},shielded}           # from the registry (pushavoid_trl.algorithms)
action_space: ${algorithm:${algo.name},action_space}  # continuous | discrete
loss_function: l2
policy_noise: 0.2       # target smoothing (Table 1)
noise_clip: 0.5
actor_delay: 2
exploration:
  kind: gaussian
  sigma_init: 0.1
  sigma_end: 0.1
  annealing_frames: 1
  switch_eps: 0.05      # share of steps whose top preference moves to a random other primitive (paper: 0);
                        # 0.1 switched 16-33% of steps (sigma noise adds to it) and a fragile actor's training
                        # episodes then almost never harvested (session 3, docs/agents.md)
# deviations from the paper (docs/agents.md); the paper's variant:
#   algo.demo_share=0 algo.critic_warmup_steps=0 algo.q_normalize=false algo.exploration.switch_eps=0
#   algo.previous_primitive=false
previous_primitive: true  # the actor also reads the last executed primitive, one-hot (paper: false; docs/agents.md)
primitive_history: 1     # K > 1: it reads the last K executed primitives instead (not in the paper; docs/agents.md)
cage_sensor: false       # true: it also reads cage_sensor, the task's entrapment detector (an oracle in-hand sensor;
                         # not in the paper; the camera cannot see the cage: docs/agents.md, "Session 23");
                         # geometry: the nearest tree points around the cage instead (30 wide; "Session 27")
q_normalize: true       # L_RL / mean|Q| (TD3+BC's scale), so lambda_t * L_BC is not swamped by Q ~ 100
demo_share: 0.25        # share of every online batch drawn from the demos (DDPGfD-style)
critic_warmup_steps: 500  # critic-only updates on the demos after BC pre-training
bc:
  expert_path: data/expert/${scenario.name}   # a ReplayBuffer.dumps() folder, or a collect_expert.py out_dir
  collect_episodes: 600  # expert_path missing: recipes/train.py collects this many demos there (paper: 600; 0: refuse)
  init_actor: null      # an actor file (<run_dir>/actor.pt): BC pre-training starts from its weights instead of a
                        # fresh actor, e.g. to fine-tune it on its own clean harvests (not in the paper)
  dagger_paths: []      # DAgger rounds (recipes/collect_expert.py learner=...): expert-labelled learner states, BC only
  collect_only_successful: true  # keep harvested demos only (tests with short episodes: false)
  clean_demos_only: false  # drop demo episodes with a severe entrapment or rigid contact (their episodes.csv row):
                           # BC, critic warm-up and demo share see clean harvests only (not in the paper)
  clean_dagger_paths: false  # the same for every dagger_paths folder (each a collect_expert.py out_dir): e.g. only
                             # the hand-overs after which the episode stayed clean (handover=caged; not in the paper)
  shortest_per_scene: 0    # k > 0 (with clean_demos_only): keep each scene's k shortest clean harvests only, of
                           # several rollouts a scene (collect_expert.py scene_repeats; not in the paper)
  contested_scenes_only: false  # true (with clean_demos_only): keep only the clean harvests of scenes where another
                                # rollout failed or collided (scene_repeats; not in the paper; docs/agents.md)
  loop_erase: false       # true: drop every demo step whose state (TCP lattice cell, gripper, phase) the episode
                          # comes back to later, keeping the step that finally left it: BC clones the way without
                          # its dithering loops (not in the paper; measured worse: docs/agents.md "Session 41")
  loop_erase_gripper_step: 0.0  # > 0: the state also holds the fingers' closure on this grid (0: open or closed
                                # only), so a 'close' held while the fingers travel is not a loop
  criterion: l2         # l2: the paper's || pi(o) - a* ||^2 | cross_entropy: the masked argmax of a* as the class of
                        # pi(o) / temperature over the feasible primitives (not in the paper; docs/agents.md)
  temperature: 0.1
  gripper_weight: 1.0   # weight of the steps where the expert opens or closes the fingers (not in the paper: 1)
  lambda_0: 1.0
  decay: 1.0e-4         # k in lambda_t = lambda_0 exp(-k t), t = actor updates
  pretrain_steps: 15000  # bc_error still falling at 5k (0.33 at 1k, 0.16 at 5k on 49k demo transitions)
  pretrain_lr: 1.0e-3
  batch_size: ${optim.batch_size}
