# Evaluation protocol of paper section 3.3: every method on the same paired scenes, 20 trials per scenario.
methods: [ae_td3, td3, dqn, rrt_connect]      # also: expert, ddpg, sac, rrt_connect_push (extra baseline)
scenarios: [single_flexible, multi_flexible, rigid, hybrid]
trials: 20
seed: 0                                        # trial i of a scenario gets the same scene for every method
reference: ae_td3                              # compared against every other method (Holm-adjusted)
alpha: 0.05
time_basis: localized                          # localized | harvested (see evaluation/metrics.py)
max_steps: 600
workers: 1                                     # >1: episodes in parallel workers
envs_per_worker: 10                            # learned methods' episodes (no video) batched N envs a process; 1 = one env each.
                                               # 10: the 20 trials of a (method, scenario) fill two waves (8 left a third, half-empty one)
backend: process                               # process (spawned local processes) | ray (Ray tasks)
ray_address: null                              # backend=ray: null = a local Ray instance, else the cluster
low_grasp: []                                  # shielded learned methods (those listed in methods) whose first close
                                               # at the fruit is lowered below its perceived centre first
                                               # (modules/low_grasp.py; not in the paper, so off: [] is its
                                               # protocol; [ae_td3] measured in docs/agents.md "Session 36")
low_grasp_below: 0.005                         # m under the fruit's centre to close at
direct_place: []                               # shielded learned methods whose held fruit is carried straight to the
                                               # bin: back 0.2 m toward the arm's base, then the bin's release point,
                                               # then open (modules/direct_place.py, the expert's place="direct"; not
                                               # in the paper, so off; measured in docs/agents.md "Session 39")
loop_break: []                                 # shielded learned methods that, back at a state they have left
                                               # loop_break_revisits times this episode, run their best primitive
                                               # not yet tried there (modules/loop_break.py; not in the paper, so
                                               # off; measured in docs/agents.md "Session 40")
loop_break_revisits: 5                         # earlier visits of a state let through
video: true                                    # film trial 0 of each scenario: true (every method), false, or [methods]
video_fps: 10
checkpoints_dir: assets/checkpoints            # <dir>/<method>.pt for the learned methods
checkpoints: {}                                # per-method file, e.g. checkpoints.td3=/path/td3.pt (any learned method)
episode_fn: pushavoid_trl.evaluation.runner:orchard_episode
episode: {}                                    # extra keyword arguments for make_orchard_env
planner:                                       # RRT-Connect baselines (planners.rrt_connect.RRTConfig; docs/rrt_connect.md)
  rrt_connect:                                 # the paper's: perceived goal, whole path to the grasp pose planned
    replan_budget: 5                           # plans per episode, the first included
    time_budget_s: 10.0                        # charged planning seconds per episode
    time_charge: fixed                         # fixed (plan_cost_s per plan, deterministic) | wall (measured)
    plan_cost_s: 0.5
    max_checks_per_plan: 20000                 # each solve's deterministic budget (state-validity checks)
  rrt_connect_push:                            # extra, labelled: planned pre-grasp, straight final approach
    time_charge: fixed
    plan_cost_s: 0.5
run_dir: null                                  # default: Hydra's run folder below

hydra:
  run:
    dir: runs/evaluate/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
