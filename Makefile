# cibc_jax — common tasks. `make help` lists them.
# Python 3.12 where one is found (the GPU image's; jax 0.11 needs it), else python3.
PYTHON ?= $(shell for p in python3.12 $$(ls -d $${PYENV_ROOT:-$$HOME/.pyenv}/versions/3.12*/bin/python3 2>/dev/null) python3; do \
            $$p -c 'import sys; sys.exit(sys.version_info[:2] < (3, 11))' 2>/dev/null && { echo $$p; break; }; done)
# The pins for that Python: constraints.txt (3.12: jax 0.11.2, as on the GPU) or constraints-py311.txt.
CONSTRAINTS ?= $(shell $(PYTHON) -c 'import sys; print("constraints.txt" if sys.version_info >= (3, 12) else "constraints-py311.txt")')
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed
TASK   ?= walker_walk
ARGS   ?=
# XLA:CPU compiles with glibc's malloc ~20% slower than with tcmalloc (the tiny run's training program at
# -O0 on 2 cores: 34 -> 27 s; docs/BENCHMARKS.md, "Test lanes"); where Debian's libtcmalloc-minimal4 is installed the
# commands below preload it (allocation only: the same programs, the same numbers). `make ... MALLOC=` turns it off.
TCMALLOC ?= $(firstword $(wildcard /usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4 /usr/lib/aarch64-linux-gnu/libtcmalloc_minimal.so.4 /usr/lib64/libtcmalloc_minimal.so.4))
MALLOC  ?= $(if $(TCMALLOC),LD_PRELOAD=$(TCMALLOC))
# The project's own commands run through it; the benches keep glibc (their figures compare across dates).
PYRUN   = $(MALLOC) $(PY)
# Two pytest workers: XLA compiles on one core, and the tests are mostly compiling.
WORKERS ?= 2
PYTEST  = $(PYRUN) -m pytest -q -n $(WORKERS) --dist loadfile --no-loadscope-reorder tests

.PHONY: help setup test test-fast test-py311 test-sharding-py311 train evaluate probe bench bench-env bench-update bench-seeds bench-train clean

help:
	@echo "make setup              create $(VENV) and install cibc_jax[dev] (pinned by constraints.txt)"
	@echo "make train TASK=walker_walk [ARGS='--frames 100000 --seeds 3']   train; --help lists every flag"
	@echo "make evaluate RUN=runs/NAME [ARGS='--video']   deterministic episodes from the newest checkpoint"
	@echo "make probe RUN=runs/NAME [ARGS='--colors easy']  the encoder's style bias from the newest checkpoint"
	@echo "make test               the whole test suite (what CI runs; times: docs/BENCHMARKS.md, Test lanes)"
	@echo "make test-fast          the tests under ~10 s each"
	@echo "make test-py311         the several-device and several-process tests on Python 3.11 / jax 0.10.2 (CI runs them too)"
	@echo "make bench              env, update, seed-loop and training benchmarks; JSON in bench_results/"

$(STAMP): pyproject.toml constraints.txt constraints-py311.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@# setuptools warns of every editable install at length (a BuildBackendWarning, a UserWarning): not for us.
	PYTHONWARNINGS=ignore::UserWarning $(PY) -m pip install -q -c $(CONSTRAINTS) -e '.[dev]'
	@$(PY) -c 'import sys, jax; print("installed: Python", sys.version.split()[0], "jax", jax.__version__)'
	@touch $(STAMP)

setup: $(STAMP)

# dm_control's reference renderer (parity tests only) needs a GL backend; OSMesa runs anywhere.
test: $(STAMP)
	MUJOCO_GL=osmesa $(PYTEST)

test-fast: $(STAMP)
	MUJOCO_GL=osmesa $(PYTEST) -m "not slow"

# The programs over several devices on Python 3.11 / jax 0.10.2 (constraints-py311.txt): XLA:CPU of
# jax 0.11.2 segfaults compiling them (the forced 4-device program, the one over two processes'
# devices), so under 3.12 those tests are skipped.
PY311_TESTS = tests/program/test_sharding.py tests/run/test_processes.py
test-py311:
	$(MAKE) setup VENV=.venv311 PYTHON=python3.11
	MUJOCO_GL=osmesa $(MALLOC) .venv311/bin/python -m pytest -q $(PY311_TESTS)

test-sharding-py311: test-py311

train: $(STAMP)
	$(PYRUN) -m cibc_jax.train --task $(TASK) $(ARGS)

# make probe RUN=runs/walker_walk [ARGS='--checkpoint 100000 --colors easy']: the encoder's style bias
probe: $(STAMP)
	@test -n "$(RUN)" || { echo "error: name the run: make probe RUN=runs/NAME"; exit 2; }
	$(PYRUN) -m cibc_jax.probe $(RUN) $(ARGS)

# make evaluate RUN=runs/walker_walk [ARGS='--episodes 10 --video --video-size 256']
evaluate: $(STAMP)
	@test -n "$(RUN)" || { echo "error: name the run: make evaluate RUN=runs/NAME"; exit 2; }
	$(PYRUN) -m cibc_jax.evaluate $(RUN) $(ARGS)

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
