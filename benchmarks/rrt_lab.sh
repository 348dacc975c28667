#!/usr/bin/env bash
# Both RRT-Connect baselines on the 4 lab scenarios x 20 paired trials, one scenario per heavy slot
# (recipes/evaluate.py, run_dir per scenario), then pooled by benchmarks/rrt_lab_tables.py.
#   nohup benchmarks/rrt_lab.sh runs/rrt_lab > runs/rrt_lab.log 2>&1 &
set -e
OUT=${1:-runs/rrt_lab}
PY=${PY:-.venv/bin/python}
HEAVY=${HEAVY:-}
for s in single_flexible multi_flexible rigid hybrid; do
  OMP_NUM_THREADS=1 $HEAVY $PY recipes/evaluate.py "methods=[rrt_connect,rrt_connect_push]" reference=rrt_connect \
    "scenarios=[$s]" trials=${TRIALS:-20} video=false workers=1 run_dir=$OUT/$s
done
$PY benchmarks/rrt_lab_tables.py $OUT
