# The README's two commands are `make run` and `make test`; both set up first.
PY      := .venv/bin/python
PIP     := .venv/bin/pip
STAMP   := .venv/.installed
export MUJOCO_GL ?= egl
ARGS    ?=

.PHONY: setup run pilot test bench clean

setup: $(STAMP)

# torch==2.13.0 first: it is the CPU wheel on disk; anything else pulls a CUDA build.
$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PIP) install -q --upgrade pip
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e ".[test,distributed]"
	touch $(STAMP)

# The main job: evaluate the committed checkpoints (assets/checkpoints/) and the planners on the paper's four
# lab scenarios, print Table 3 / pooled tables, write figure12.png and videos under runs/evaluate/.
# The paper's protocol: 20 paired trials per scenario and method; the learned methods' episodes run batched
# (envs_per_worker=10 in recipes/conf/evaluate.yaml), two worker processes; only the reference method (AE-TD3) is
# filmed (a filmed episode runs on its own unbatched env). ARGS="trials=5" is a quick look, ARGS="video=true" films all.
RUN_DEFAULTS := trials=20 workers=2 "video=[ae_td3]"
run: setup
	OMP_NUM_THREADS=1 $(PY) recipes/evaluate.py $(RUN_DEFAULTS) $(ARGS)

# One rendered episode of the scripted pilot (the world's smoke test): video, map PLY and map figure in runs/pilot/.
pilot: setup
	$(PY) -m pushavoid_trl.run $(ARGS)

# Two test processes (pytest-xdist), one torch thread each: the suite's cost is spread over many tests of a few to
# 50 s, so two workers share it evenly (401 s on a 2-core AMD EPYC; one worker took 1049-1104 s on a slower day
# there: docs/testing.md).
test: setup
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -n 2 tests

bench: setup
	for b in benchmarks/*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf .venv
