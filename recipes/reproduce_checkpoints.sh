#!/usr/bin/env bash
# Reproduce assets/checkpoints/*.pt on 2 cores, two heavy processes at a time (docs/agents.md, "Training here"):
#   1. the paper's 600 expert demonstrations on `random`, through the full pipeline, in two shards, merged;
#   2. bc (AE-TD3's BC pre-training alone: the ladder's BC rung and AE-TD3's starting actor);
#   3. two lanes, one process each: ae_td3 -> ddpg and bc -> td3 -> dqn -> sac (AE-TD3 runs the same BC
#      pre-training itself, so it need not wait for bc), the same frame budget (FRAMES) for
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
train() {  # train ALGO [extra overrides...]: skipped once <run_dir>/actor.pt exists
  local algo=$1; shift
  [ -f "$RUNS/$algo/actor.pt" ] && return 0
  case $algo in bc|ae_td3) set -- "algo.bc.expert_path=$EXPERT" "$@" ;; esac
  $PY -m recipes.train algo=$algo run_dir="$RUNS/$algo" "${common[@]}" "$@" > "$RUNS/$algo.log" 2>&1
}
# DAgger rounds (algo.bc.dagger_paths) are an option, not part of this campaign: round 1 lowered BC's held-out
# success (docs/agents.md, "Training here").
lane() { for a in "$@"; do [[ " $ONLY " == *" $a "* ]] && train $a "${extra[@]}"; done; return 0; }
# AE-TD3 starts from the BC actor: no random-action warm-up (the baselines keep preset=cpu's 5,000 frames)
(extra=(train.init_random_frames=0); lane ae_td3; extra=(); lane ddpg) &
(extra=(); lane bc td3 dqn sac) &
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
