# spatial-graft: every target works on a fresh machine with only Python >= 3.11 and make.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
export PYTHONPATH := $(CURDIR)
# Fewer threads fight over 2 CI cores; XLA's CPU client is used everywhere here.
export JAX_PLATFORMS ?= cpu

.PHONY: setup demo experiment ablate base test test-all test-long bench notebooks lint invariant cost

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

setup: $(VENV)/.installed

# The main job on the embedded default suite (CPU is enough); see README.
demo: setup
	$(PY) -m benchmarks.run.demo

# The paper's protocol on the whole suite (<= 3 h on the 2-core CPU, resumable; `gpu` preset for one GPU).
experiment: setup
	$(PY) -m benchmarks.run.experiment cpu

# The ablations (Fig. ablations) as one sweep of trained arms: hours on the 2-core CPU, resumable.
ablate: setup
	$(PY) -m benchmarks.run.ablate cpu

# Rebuild the CPU recipe's base (benchmarks/assets/pi05_mini_base): hours on the 2-core CPU, resumable. The
# shipped default, benchmarks/assets/dit_mini_base, is built on one GPU: benchmarks/gpu/base_asset.sh.
base: setup
	$(PY) -m benchmarks.run.base_asset cpu

# The fast suite (pyproject's addopts deselect `slow`): minutes on 2 cores; prints its 15 slowest tests.
test: setup
	$(PY) -m pytest -q --durations=15

# The heavy end-to-end tests (marker `slow`) but the `long` ones: CI (.ci/run) runs `make test` and this.
test-all: setup
	$(PY) -m pytest -q -m "slow and not long" --durations=15

# The expert success tables (marker `long`): over an hour on 2 cores, more than CI's budget; by hand.
test-long: setup
	$(PY) -m pytest -q -m long --durations=15

bench: setup
	$(PY) -m benchmarks.perf.graft_bench --quick
	$(PY) -m benchmarks.perf.host_latency --quick
	$(PY) -m benchmarks.perf.sim_bench --quick
	$(PY) -m benchmarks.perf.serve_latency --quick
	$(PY) -m benchmarks.perf.train_step

notebooks: setup
	$(PY) -m pytest -q -m slow tests/test_notebooks.py

lint: setup
	$(PY) -m ruff check .

invariant: setup
	$(PY) -m graft_jax.invariant

cost: setup
	$(PY) -m graft_jax.cost
