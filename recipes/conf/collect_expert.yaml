# Expert demonstrations for BC (paper section 2.4: 600 trajectories, about 150,000 steps).
episodes: 600                     # episodes to attempt in total (a resumed run counts those already on disk)
first_episode: 0                  # a shard: attempt episodes first_episode .. episodes-1 (merge shards with +merge=[...])
scenarios: [random]               # episode i runs scenarios[i % len(scenarios)]
only_scenarios: null              # a subset of scenarios: attempt only their episodes, numbered and seeded as in the
                                  # whole mixture (collect one family's share again; merge with the others' shards).
                                  # With +merge=[...]: keep only these families' episodes of the merged folders
seed: 0                           # episode i gets env seed  seed + i
max_steps: 600
only_successful: true             # store harvested episodes only
render_camera: true               # raw pipeline only: the camera localizes the fruit (false: faster)
pipeline: full                    # full: pushavoid_trl.make_env (perception + shield), stores the 425-d observation
                                  # raw: the bare env (observation-free keys; fast, for tests)
out_dir: data/expert              # ReplayBuffer (LazyMemmapStorage) under out_dir/buffer, episodes.csv, logs
max_transitions: 200000           # storage capacity
num_envs: 8                       # pipeline=full expert demos: envs batched in one process per scenario
                                  # (make_env(num_envs=N), one expert per env; 1: one unbatched env). DAgger
                                  # rounds, DART and the raw pipeline run one env
expert: null                      # ExpertConfig fields, e.g. 'expert={finger_push: false}': the paper's push from below
                                  # (the default pushes each branch onto the finger that faces it and rehearses a few
                                  # variants of its plan first, lookahead: ~3x the wall time, docs/expert.md;
                                  # the committed bc/ae_td3 imitate the push from below, which BC clones better:
                                  # docs/agents.md, "Session 12")
store_keys:                       # stored keys ("a/b" = nested); pipeline.REPLAY_EXCLUDED_KEYS are never stored
  - observation
  - action                        # the expert's +1/-1 preference vector (what BC regresses the actor on)
  - expert_index
  - action_mask
  - previous_primitive            # the primitive executed at the step before (what a learner with the input saw)
  - task
  - next/observation
  - next/previous_primitive
  - next/reward
  - next/done
  - next/terminated
  - next/truncated
learner: null                     # an actor checkpoint: a DAgger round (the learner drives, the expert labels;
                                  # the stored action is the expert's label; needs only_successful=false)
handover: null                    # [low, high] with learner: hand-over demos, the learner drives for k steps (k drawn
                                  # per episode in [low, high]), then the expert takes over, plans afresh (its
                                  # lookahead, if on, rehearses from there) and drives to the end; only its steps are
                                  # stored (BC data: algo.bc.dagger_paths; only_successful applies). caged: hand over
                                  # at the first step a branch is in the finger cage (info/entrapment)
labels: expert                    # learner (with learner=): the learner drives, batched, and its own executed preference
                                  # vector is the stored label (self-imitation demos: BC on the learner's own harvests)
explore_eps: 0.0                  # labels=learner: share of steps whose top preference moves to a random other Cartesian
                                  # move (never open/close: EpisodeSeededSwitch, seeded per episode from seed)
direct_place: false               # labels=learner: the held fruit goes straight to the bin under DirectPlace
                                  # (modules/direct_place.py; its moves are the stored labels, never explored)
low_grasp: false                  # labels=learner: the learner's first close on the fruit runs under LowGrasp
                                  # (modules/low_grasp.py: lowered first; its steps are the stored labels)
scene_repeats: 1                  # episode i plays scene seed + i // scene_repeats (labels=learner: K explored rollouts
                                  # of each scene)
expert_share: 1.0                 # DAgger's beta: share of steps that execute the expert's action (learner only)
perturb_share: 0.0                # DART: share of the expert's steps that execute a random Cartesian primitive
                                  # instead; every step stores the expert's label (BC data: algo.bc.dagger_paths)
cage_sensor: false                # true (pipeline=full): also store cage_sensor, the task's entrapment detector as an
                                  # input, for an actor with algo.cage_sensor=true (an oracle sensor; docs/agents.md);
                                  # geometry: the nearest tree points around the cage, for algo.cage_sensor=geometry
camera_pitch_deg: 0.0             # the eye-in-hand camera's pitch down (0: the shipped mount; env.camera_pitch_deg of
                                  # the actor that will clone these). Recorded in out_dir/camera.json: a resumed or
                                  # merged folder, and training on it, must use the same
resume: true                      # continue from what out_dir holds (false: refuse a non-empty out_dir)

hydra:
  run:
    dir: ${out_dir}/hydra/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
