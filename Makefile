# The README's two commands are `make run` and `make test`; both set up first.
PY      := .venv/bin/python
PIP     := .venv/bin/pip
STAMP   := .venv/.installed
export MUJOCO_GL ?= egl
ARGS    ?=

.PHONY: setup run test bench clean

setup: $(STAMP)

# torch==2.13.0 first: it is the CPU wheel on disk; anything else pulls a CUDA build.
$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PIP) install -q --upgrade pip
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e ".[test,distributed]"
	touch $(STAMP)

run: setup
	$(PY) -m pushavoid_trl.run $(ARGS)

test: setup
	$(PY) -m pytest -q tests

bench: setup
	for b in benchmarks/*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf .venv
