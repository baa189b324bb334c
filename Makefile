# cibc_jax — common tasks. `make help` lists them.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed
TASK   ?= walker_walk
ARGS   ?=
# Two pytest workers: XLA compiles on one core, and the tests are mostly compiling.
WORKERS ?= 2
PYTEST  = $(PY) -m pytest -q -n $(WORKERS) --dist loadfile tests

.PHONY: help setup test test-fast train bench bench-env bench-update bench-seeds bench-train clean

help:
	@echo "make setup              create $(VENV) and install cibc_jax[dev] (pinned by constraints.txt)"
	@echo "make train TASK=walker_walk [ARGS='--frames 100000 --seeds 3']   train; --help lists every flag"
	@echo "make test               the whole test suite (what CI runs; ~17.5 min on 2 CPU cores, cold)"
	@echo "make test-fast          the tests under ~10 s each (~2.5 min on 2 CPU cores, cold)"
	@echo "make bench              env, update, seed-loop and training benchmarks; JSON in bench_results/"

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	@touch $(STAMP)

setup: $(STAMP)

# dm_control's reference renderer (parity tests only) needs a GL backend; OSMesa runs anywhere.
test: $(STAMP)
	MUJOCO_GL=osmesa $(PYTEST)

test-fast: $(STAMP)
	MUJOCO_GL=osmesa $(PYTEST) -m "not slow"

train: $(STAMP)
	$(PY) -m cibc_jax.train --task $(TASK) $(ARGS)

bench: bench-env bench-update bench-seeds bench-train

bench-env: $(STAMP)
	$(PY) experiments/bench_env.py $(ARGS)

bench-update: $(STAMP)
	$(PY) experiments/bench_update.py $(ARGS)

bench-seeds: $(STAMP)
	$(PY) experiments/bench_seeds.py $(ARGS)

bench-train: $(STAMP)
	$(PY) experiments/bench_train.py $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache bench_results .jax_cache
