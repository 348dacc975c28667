#!/usr/bin/env bash
# Reproduce assets/checkpoints/*.pt on 2 cores, two heavy processes at a time (docs/agents.md, "Training here"):
#   1. the paper's 600 expert demonstrations on `random` plus 320 on the four lab families, through the full
#      pipeline, in shards two at a time, merged into data/expert/random600_lab320;
#   1b. only with DART=<folder prefix>: 320 noise-injected expert episodes on the lab families, rigid and hybrid
#      twice as often (20% of the expert's steps execute a random Cartesian primitive, every step stores its
#      label; episodes 3000-3319), BC data beside the demos (algo.bc.dagger_paths). Measured worse, so off:
#      DART=data/dart/lab320 gave BC 53/80 validation trials against the demos alone's 62/80 (docs/agents.md);
#   2. bc (AE-TD3's BC pre-training alone: the ladder's BC rung and AE-TD3's starting actor);
#   3. the online phase on SCENARIO (default `lab`: each episode draws one of the four lab families that make run
#      evaluates; held-out evals and keep_best on the same mixture), two lanes, one process each:
#      ae_td3 -> ddpg and bc -> td3 -> dqn -> sac (AE-TD3 runs the same BC
#      pre-training itself, so it need not wait for bc), the same frame budget (FRAMES) for
#      every agent, each run resumable (rerun this script: finished runs are skipped, a killed run continues
#      from its checkpoint, and a larger FRAMES extends finished runs from their last checkpoint;
#      ONLY="bc ae_td3" limits a rerun to those agents), each keeping its best evaluated
#      actor (eval.keep_best: best_actor.pt, the starting actor included);
#   4. AE-TD3's shipped actor chosen on 80 validation trials between its starting actor and keep_best's (below);
#   4b. its self-imitation round (SELF=1, the default): that actor drives 800 explored lab episodes and is
#      fine-tuned on its own clean harvests; the result ships if it makes more clean harvests on 160 validation trials;
#   4c. its direct-place round (DIRECT=1, the default; session 39): the picked actor drives 320 explored lab
#      episodes (2 rollouts of 160 scenes) with its held fruit carried by DirectPlace, and is fine-tuned (10000 BC
#      steps at 3e-4) on its clean harvests, so it learns the short place; it ships by the same rule, on seed=7|8;
#   5. the actors copied to assets/checkpoints/ and their table and training curves written.
# Every run batches its 8 envs in one process (collector.envs_per_worker=8) with one torch thread.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
export PYTHONPATH=. OMP_NUM_THREADS=1
FRAMES=${FRAMES:-40000}
EXPERT=${EXPERT:-data/expert/random600_lab320}
# the demonstrator: the committed bc.pt / ae_td3.pt imitate session 7's push from below, with the gripper-stall
# wait of its time (4 steps; session 13 made it 1, docs/expert.md), the default here.
# EXPERT_PUSH=expert=null collects with ExpertConfig's default, session 11's push onto the facing finger: fewer
# entrapment steps of its own, but BC on its 920 demos harvested 69/80 validation trials against 76/80, with the
# same harmful-collision share and 17.1 s against 14.2 s (docs/agents.md, "Session 12").
# Since session 14 each demo episode is seeded on its own (scene seed + i as the first draw, detector noise and map
# subsampling reseeded per episode; docs/expert.md), so a rerun collects the same expert on other scenes and noise
# than the committed files' session-10 demos: a BC of the same recipe, not the same bytes (session 14's rerun of
# this step: 72/80 validation trials, 23.6% harmful, against the committed file's 75/80, 28.0%; docs/agents.md).
PAPER_PUSH='expert={finger_push: false, grip_stall_steps: 4, lookahead: false}'
EXPERT_PUSH=${EXPERT_PUSH-$PAPER_PUSH}
RUNS=${RUNS:-runs/train}
SCENARIO=${SCENARIO:-lab}
mkdir -p "$RUNS" assets/checkpoints

collect() {  # collect OUT_DIR FIRST LAST SCENARIOS [overrides...]: one shard (skipped once finished; resumes otherwise)
  local out=$1 first=$2 last=$3 scenarios=$4; shift 4
  local rows=0; [ -f "$out/episodes.csv" ] && rows=$(($(wc -l < "$out/episodes.csv") - 1))
  [ "$rows" -ge $((last - first)) ] && return 0
  $PY recipes/collect_expert.py first_episode=$first episodes=$last "scenarios=$scenarios" out_dir="$out" "$@" \
    > "$RUNS/collect_$(basename "$out").log" 2>&1
}
lab="[single_flexible,multi_flexible,rigid,hybrid]"
if [ ! -f "$EXPERT/episodes.csv" ]; then
  # the paper's 600 on `random` (episodes 0-599), then 320 on the four lab families (episodes 600-919, seeds
  # 600-919; the evaluation trials' seeds are SeedSequence hashes, runner.paired_seed), two shards at a time
  (collect data/expert/random_0 0 300 "[random]" "$EXPERT_PUSH"; collect data/expert/lab320_0 600 760 "$lab" "$EXPERT_PUSH") &
  (collect data/expert/random_1 300 600 "[random]" "$EXPERT_PUSH"; collect data/expert/lab320_1 760 920 "$lab" "$EXPERT_PUSH") &
  wait
  $PY recipes/collect_expert.py "+merge=[data/expert/random_0,data/expert/random_1,data/expert/lab320_0,data/expert/lab320_1]" \
    out_dir="$EXPERT" max_transitions=300000
fi

# DART shards (skipped once finished, resumed otherwise); unset (the default): BC on the demos alone
DART=${DART:-}
if [ -n "$DART" ]; then
  dart=(perturb_share=0.2 max_transitions=100000)
  lab2="[single_flexible,multi_flexible,rigid,hybrid,rigid,hybrid]"
  collect "${DART}_0" 3000 3160 "$lab2" "${dart[@]}" & collect "${DART}_1" 3160 3320 "$lab2" "${dart[@]}" &
  wait
  bc_data=("algo.bc.dagger_paths=[${DART}_0,${DART}_1]")
else
  bc_data=()
fi

common=(preset=cpu scenario=$SCENARIO seed=0 num_threads=1 progress=false resume=true
        collector.envs_per_worker=8 train.total_frames=$FRAMES eval.keep_best=true
        eval.interval_frames=10000 eval.episodes=10 checkpoint.interval_frames=10000)
ONLY=${ONLY:-bc ae_td3 td3 dqn ddpg sac}
trained_frames() {  # frames behind <run_dir>/actor.pt (-1: none yet)
  [ -f "$1/actor.pt" ] || { echo -1; return; }
  $PY -c "import sys, torch; print(torch.load(sys.argv[1], weights_only=True)['counters']['frames'])" "$1/actor.pt"
}
train() {  # train ALGO [extra overrides...]: skipped once its actor.pt holds FRAMES (bc: once it exists); a run
  # that finished with fewer frames resumes from its last checkpoint up to FRAMES
  local algo=$1; shift
  local done_frames; done_frames=$(trained_frames "$RUNS/$algo")
  if [ "$done_frames" -ge 0 ] && { [ "$algo" = bc ] || [ "$done_frames" -ge "$FRAMES" ]; }; then return 0; fi
  case $algo in bc|ae_td3) set -- "algo.bc.expert_path=$EXPERT" "${bc_data[@]}" "$@" ;; esac
  $PY -m recipes.train algo=$algo run_dir="$RUNS/$algo" "${common[@]}" "$@" > "$RUNS/$algo.log" 2>&1
}
# Learner-driven DAgger rounds (collect_expert.py learner=...) are an option, not part of this campaign: round 1
# lowered BC's held-out success (docs/agents.md, "Training here"); the DART shards above are expert-driven.
lane() { for a in "$@"; do [[ " $ONLY " == *" $a "* ]] && train $a "${extra[@]}"; done; return 0; }
# AE-TD3 starts from the BC actor: no random-action warm-up (the baselines keep preset=cpu's 5,000 frames)
(extra=(train.init_random_frames=0); lane ae_td3; extra=(); lane ddpg) &
(extra=(); lane bc td3 dqn sac) &
wait

# AE-TD3's pick. keep_best ranks actors on 10 held-out episodes (standard error ~0.15): session 6's keep_best
# actor (0.7 there, against 0.6 at the start) harvested 42/80 validation trials, its starting actor 55/80. So the
# shipped file is the better of the two on 80 validation trials (evaluate seed=1: paired scenes disjoint from
# make run's seed=0), the starting actor on a tie. It runs whatever ONLY says (the copy below copies every run), and
# a validation is redone once its actor file is newer than its records (an extended run's new best).
harvests() { $PY -c "import csv, sys; print(sum(r['harvested'] == 'True' for r in csv.DictReader(open(sys.argv[1]))))" "$1"; }
ae_pick="$RUNS/ae_td3/best_actor.pt"
if [ -f "$RUNS/ae_td3/start_actor.pt" ] && cmp -s "$RUNS/ae_td3/start_actor.pt" "$ae_pick"; then
  ae_pick="$RUNS/ae_td3/start_actor.pt"  # keep_best kept the start: nothing to choose between
elif [ -f "$RUNS/ae_td3/start_actor.pt" ] && [ -f "$ae_pick" ]; then
  for c in start best; do
    [ "$RUNS/validation/ae_td3_$c/records.csv" -nt "$RUNS/ae_td3/${c}_actor.pt" ] || $PY recipes/evaluate.py methods=[ae_td3] reference=ae_td3 seed=1 \
      trials=20 video=false workers=2 checkpoints.ae_td3="$RUNS/ae_td3/${c}_actor.pt" \
      run_dir="$RUNS/validation/ae_td3_$c" > "$RUNS/validation_ae_td3_$c.log" 2>&1
  done
  if [ "$(harvests "$RUNS/validation/ae_td3_start/records.csv")" -ge "$(harvests "$RUNS/validation/ae_td3_best/records.csv")" ]; then
    ae_pick="$RUNS/ae_td3/start_actor.pt"
  fi
fi

# 4b. Self-imitation (session 21, docs/agents.md): the picked actor drives 800 lab episodes, 4 explored rollouts of each
# of 200 scenes (explore_eps 0.05: a random Cartesian move instead of its choice on 5% of steps, seeded per episode;
# scene seeds 5000000+, disjoint from the demos' and from the evaluations' SeedSequence trials), two shards; BC
# fine-tunes it on its own clean harvests (no severe entrapment, no rigid contact; 3000 steps at lr 1e-4), and the
# fine-tuned actor ships if it makes more clean harvests than the picked one on 160 validation trials (seeds 1 and 2:
# on the 80 of seed 1 alone, session 21's pick was luck, docs/agents.md "Session 22").
SELF=${SELF:-1}
clean_harvests() { $PY -c "import csv, sys; print(sum(r['harvested'] == 'True' and r['harmful_collision'] == 'False' for f in sys.argv[1:] for r in csv.DictReader(open(f))))" "$@"; }
validate() {  # validate NAME ACTOR SEED...: 80 validation trials a seed, redone once the actor file is newer than their records
  local name=$1 actor=$2 seed; shift 2
  for seed in "$@"; do
    [ "$RUNS/validation_seed$seed/$name/records.csv" -nt "$actor" ] || $PY recipes/evaluate.py methods=[ae_td3] \
      reference=ae_td3 seed=$seed trials=20 video=false workers=2 checkpoints.ae_td3="$actor" \
      run_dir="$RUNS/validation_seed$seed/$name" > "$RUNS/validation_seed${seed}_$name.log" 2>&1
  done
}
self_round() {  # self_round NAME EPISODES STEPS LR "SEEDS" [collect overrides...]: the picked actor's explored lab
                # rollouts in two shards side by side, merged into data/self/NAME; BC fine-tunes it (STEPS at LR) on
                # their clean harvests (algo=ae_td3 with no frames: its BC pre-training alone, = algo=bc's bit for
                # bit); the result becomes the pick if it makes more clean harvests on the trials of SEEDS
  local name=$1 n=$2 steps=$3 lr=$4 seeds=$5 half=$(($2 / 2)) seed; shift 5
  local self=(learner="$ae_pick" labels=learner explore_eps=0.05 max_transitions=120000 "$@")
  collect data/self/${name}_0 0 $half "$lab" "${self[@]}" & collect data/self/${name}_1 $half $n "$lab" "${self[@]}" &
  wait
  [ -f data/self/$name/episodes.csv ] || $PY recipes/collect_expert.py "+merge=[data/self/${name}_0,data/self/${name}_1]" \
    out_dir=data/self/$name max_transitions=220000
  [ -f "$RUNS/ae_td3_$name/actor.pt" ] || $PY -m recipes.train algo=ae_td3 train.total_frames=0 preset=cpu scenario=$SCENARIO seed=0 num_threads=1 \
    progress=false algo.bc.expert_path=data/self/$name algo.bc.collect_episodes=0 algo.bc.clean_demos_only=true \
    algo.bc.init_actor="$ae_pick" algo.bc.pretrain_steps=$steps algo.bc.pretrain_lr=$lr run_dir="$RUNS/ae_td3_$name" \
    > "$RUNS/ae_td3_$name.log" 2>&1
  validate ae_td3_pick "$ae_pick" $seeds
  validate ae_td3_$name "$RUNS/ae_td3_$name/actor.pt" $seeds
  local files_new=() files_pick=()
  for seed in $seeds; do
    files_new+=("$RUNS/validation_seed$seed/ae_td3_$name/records.csv")
    files_pick+=("$RUNS/validation_seed$seed/ae_td3_pick/records.csv")
  done
  if [ "$(clean_harvests "${files_new[@]}")" -gt "$(clean_harvests "${files_pick[@]}")" ]; then
    ae_pick="$RUNS/ae_td3_$name/actor.pt"
  fi
}
if [[ " $ONLY " == *" ae_td3 "* && -f "$ae_pick" ]]; then
  # 4b. session 21's round: 4 explored rollouts of each of 200 lab scenes, judged on seed=1|2
  if [ "$SELF" = 1 ]; then self_round lab800 800 3000 1e-4 "1 2" scene_repeats=4 seed=5000000; fi
  # 4c. session 39's direct-place round: 2 rollouts of each of 160 new scenes, the held fruit carried by
  # DirectPlace, so the demos show the actor's own approach and the short place; judged on seed=7|8
  DIRECT=${DIRECT:-1}
  if [ "$DIRECT" = 1 ]; then
    self_round dp_lab320 320 10000 3e-4 "7 8" scene_repeats=2 seed=9500000 direct_place=true
  fi
fi

curves=()
for a in bc ae_td3 td3 dqn ddpg sac; do
  if [ -f "$RUNS/$a/actor.pt" ]; then
    best="$RUNS/$a/best_actor.pt"; [ -f "$best" ] || best="$RUNS/$a/actor.pt"
    [ $a = ae_td3 ] && best="$ae_pick"
    cp "$best" assets/checkpoints/$a.pt
    [ $a = bc ] || curves+=("$RUNS/$a")
  fi
done
$PY recipes/checkpoint_table.py assets/checkpoints > assets/checkpoints/TABLE.md
$PY recipes/plot_training_curves.py "runs=[$(IFS=,; echo "${curves[*]}")]"
