# flockrl: `make demo` and `make test` set up .venv when it is missing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo lint test test-fast test-all bench clean

setup: $(STAMP)

# torch first: 2.13.0 is the CPU build on these machines' disk; an unpinned torch pulls GBs of CUDA.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install torch==2.13.0
	$(BIN)/pip install -e '.[dev,fly]'
	touch $@

demo: setup
	$(BIN)/flockrl-train experiment=demo

lint: setup
	$(BIN)/ruff check flockrl scenarios plugins tests benchmarks hydra_plugins
	$(BIN)/ruff format --check flockrl scenarios plugins tests benchmarks hydra_plugins

# One pytest worker per core (pytest-xdist), each test file on one worker: its module fixtures made once.
test: setup lint
	$(BIN)/python -m pytest -q -n auto --dist loadfile

# The library layer alone (tests marked fast: no app, no Hydra run), in under a minute.
test-fast: setup
	$(BIN)/python -m pytest -q -m 'fast and not slow'

# Everything, the slow tests included.
test-all: setup
	$(BIN)/python -m pytest -q -m ''

bench: setup
	$(BIN)/python benchmarks/bench_env.py

clean:
	rm -rf $(VENV) *.egg-info
