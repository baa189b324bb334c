# cibc_jax — common tasks. `make help` lists them.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed
TASK   ?= walker_walk
ARGS   ?=
# dm_control's reference renderer (parity tests only) needs a GL backend; OSMesa runs anywhere.
export MUJOCO_GL ?= osmesa

.PHONY: help setup test test-fast train bench bench-env bench-update bench-seeds clean

help:
	@echo "make setup              create $(VENV) and install cibc_jax[dev] (pinned by constraints.txt)"
	@echo "make test               run the whole test suite (what CI runs)"
	@echo "make test-fast          skip the dm_control parity tests"
	@echo "make train TASK=walker_walk [ARGS='--frames 100000 --seeds 3']"
	@echo "make bench              env, update and seed-loop benchmarks; JSON goes to bench_results/"

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	@touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

test-fast: $(STAMP)
	$(PY) -m pytest -q tests -m "not slow"

train: $(STAMP)
	$(PY) -m cibc_jax.train --task $(TASK) $(ARGS)

bench: bench-env bench-update bench-seeds

bench-env: $(STAMP)
	$(PY) experiments/bench_env.py $(ARGS)

bench-update: $(STAMP)
	$(PY) experiments/bench_update.py $(ARGS)

bench-seeds: $(STAMP)
	$(PY) experiments/bench_seeds.py $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache bench_results
