#!/usr/bin/env bash
# Reproduce assets/checkpoints/*.pt on 2 cores, two heavy processes at a time (docs/agents.md, "Training here"):
#   1. the paper's 600 expert demonstrations on `random`, through the full pipeline, in two shards, merged;
#   2. bc_r0 (AE-TD3's BC pre-training alone on the demos), then DAgger: each round rolls the last BC actor out
#      with the privileged expert labelling every visited state (recipes/collect_expert.py learner=...), in two
#      shards, and BC retrains on the demos plus every round so far (algo.bc.dagger_paths); the last one is `bc`,
#      the ladder's BC rung and AE-TD3's starting actor;
#   3. two lanes, one process each: ae_td3 -> ddpg and td3 -> dqn -> sac, the same frame budget (FRAMES) for
#      every agent, each run resumable (rerun this script: finished runs are skipped, a killed run continues
#      from its checkpoint; ONLY="bc ae_td3" limits a rerun to those agents), each keeping its best evaluated
#      actor (eval.keep_best: best_actor.pt, the starting actor included);
#   4. the actors copied to assets/checkpoints/ and their table and training curves written.
# Every run batches its 8 envs in one process (collector.envs_per_worker=8) with one torch thread.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
export PYTHONPATH=. OMP_NUM_THREADS=1
FRAMES=${FRAMES:-40000}
EXPERT=${EXPERT:-data/expert/random}
RUNS=${RUNS:-runs/train}
mkdir -p "$RUNS" assets/checkpoints

if [ ! -f "$EXPERT/episodes.csv" ]; then
  for k in 0 1; do
    $PY recipes/collect_expert.py first_episode=$((k * 300)) episodes=$((k * 300 + 300)) \
      out_dir="${EXPERT}_$k" > "$RUNS/collect_$k.log" 2>&1 &
  done
  wait
  $PY recipes/collect_expert.py "+merge=[${EXPERT}_0,${EXPERT}_1]" out_dir="$EXPERT"
fi

common=(preset=cpu scenario=random seed=0 num_threads=1 progress=false resume=true
        collector.envs_per_worker=8 train.total_frames=$FRAMES eval.keep_best=true
        eval.interval_frames=10000 eval.episodes=10 checkpoint.interval_frames=10000)
ONLY=${ONLY:-bc ae_td3 td3 dqn ddpg sac}
ROUNDS=()  # DAgger round folders so far (BC's extra data)
train() {  # train ALGO RUN_NAME [extra overrides...]: skipped once <run_dir>/actor.pt exists
  local algo=$1 name=$2; shift 2
  [ -f "$RUNS/$name/actor.pt" ] && return 0
  case $algo in bc|ae_td3) set -- "algo.bc.expert_path=$EXPERT" "algo.bc.dagger_paths=[$(IFS=,; echo "${ROUNDS[*]}")]" "$@" ;; esac
  $PY -m recipes.train algo=$algo run_dir="$RUNS/$name" "${common[@]}" "$@" > "$RUNS/$name.log" 2>&1
}
dagger_round() {  # dagger_round K LEARNER SHARE FIRST_SEED SCENARIOS: 2 shards x 50 episodes of K's round
  local k=$1 learner=$2 share=$3 first=$4 scenarios=$5
  for s in a b; do
    local f=$first; [ $s = b ] && f=$((first + 50))
    [ -f "data/dagger/r${k}_$s/episodes.csv" ] && [ "$(($(wc -l < "data/dagger/r${k}_$s/episodes.csv") - 1))" -ge 50 ] && continue
    $PY recipes/collect_expert.py learner="$learner" expert_share=$share only_successful=false "scenarios=$scenarios" \
      first_episode=$f episodes=$((f + 50)) max_transitions=40000 out_dir="data/dagger/r${k}_$s" \
      > "$RUNS/dagger_r${k}_$s.log" 2>&1 &
  done
  wait
  ROUNDS+=("data/dagger/r${k}_a" "data/dagger/r${k}_b")
}
if [[ " $ONLY " == *" bc "* || " $ONLY " == *" ae_td3 "* ]]; then
  train bc bc_r0
  # round 1 beside the demos' own distribution (random, a quarter of the steps the expert's); round 2 on every
  # scenario family (seeds 2000+, disjoint from the demos, the held-out evals and the lab trials 0-19)
  dagger_round 1 "$RUNS/bc_r0/actor.pt" 0.25 1000 "[random]"
  train bc bc_r1
  dagger_round 2 "$RUNS/bc_r1/actor.pt" 0.1 2000 "[random,single_flexible,multi_flexible,rigid,hybrid]"
  train bc bc
fi
lane() { for a in "$@"; do [[ " $ONLY " == *" $a "* ]] && train $a $a "${extra[@]}"; done; return 0; }
# AE-TD3 starts from the BC actor: no random-action warm-up (the baselines keep preset=cpu's 5,000 frames)
(extra=(train.init_random_frames=0); lane ae_td3; extra=(); lane ddpg) &
(extra=(); lane td3 dqn sac) &
wait

curves=()
for a in bc ae_td3 td3 dqn ddpg sac; do
  if [ -f "$RUNS/$a/actor.pt" ]; then
    best="$RUNS/$a/best_actor.pt"; [ -f "$best" ] || best="$RUNS/$a/actor.pt"
    cp "$best" assets/checkpoints/$a.pt
    [ $a = bc ] || curves+=("$RUNS/$a")
  fi
done
$PY recipes/checkpoint_table.py assets/checkpoints > assets/checkpoints/TABLE.md
$PY recipes/plot_training_curves.py "runs=[$(IFS=,; echo "${curves[*]}")]"
