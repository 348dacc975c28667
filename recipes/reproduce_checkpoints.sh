#!/usr/bin/env bash
# Reproduce assets/checkpoints/*.pt: expert demonstrations, then the five agents on `random`, two at a time.
# This is the session-sized budget the committed checkpoints were trained with (12k frames each, about
# 10 min per agent on 2 cores); `preset=cpu` alone is the hour-sized run and `preset=paper` is Table 1.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONPATH=. OMP_NUM_THREADS=1
FRAMES=${FRAMES:-12000}
EXPERT=${EXPERT:-data/expert/random}
[ -f "$EXPERT/buffer/storage/storage_metadata.json" ] || \
  $PY recipes/collect_expert.py episodes=${EXPERT_EPISODES:-40} scenarios=[random] out_dir=$EXPERT
common=(preset=cpu scenario=random num_threads=1 progress=false
        train.total_frames=$FRAMES train.init_random_frames=1500 train.frames_per_batch=500
        eval.interval_frames=6000 eval.episodes=4 checkpoint.interval_frames=4000)
bc=(algo.bc.expert_path=$EXPERT/buffer algo.bc.pretrain_steps=1000)
train() {
  local extra=(); [ "$1" = ae_td3 ] && extra=("${bc[@]}")
  $PY -m recipes.train algo=$1 run_dir=runs/train/$1 "${common[@]}" "${extra[@]}" > runs/train/$1.log 2>&1
}
mkdir -p runs/train assets/checkpoints
train ae_td3 & train td3 & wait
train dqn & train sac & wait
train ddpg
for a in ae_td3 td3 dqn sac ddpg; do cp runs/train/$a/actor.pt assets/checkpoints/$a.pt; done
$PY recipes/plot_training_curves.py runs=[runs/train/ae_td3,runs/train/td3,runs/train/sac,runs/train/ddpg]
