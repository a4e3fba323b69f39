# Every target goes through the virtualenv; the first use creates it, later uses do nothing
# (the stamp file is newer than pyproject.toml).
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
WORKERS ?= 2
# Data-parallel learner ranks (runtime.learners); docs/scaling.md "In brief" says why 1.
LEARNERS ?= 1
# The 2-core recipe (batch 256, lr 4e-4): chosen by time to quality, docs/scaling.md "Batch
# size"; CONFIG=configs/local.yaml trains the paper's Table I recipe (batch 64).
CONFIG  ?= configs/local-b256.yaml
# Extra `poaql train` options, e.g. ARGS="--set train.max_minutes=120".
ARGS    ?=

.PHONY: venv test test-cluster test-fast lint format bench train-local reproduce clean

venv: $(STAMP)

# POGEMA (`poaql eval --pogema`, docs/pogema.md) goes in without its pins, which clash with ours.
$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	$(BIN)/pip install --quiet --no-deps pogema==1.4.0
	@touch $(STAMP)

# The two-node cluster test (tests/test_cluster.py, marker `cluster`) runs on its own:
# `make test-cluster`.
test: $(STAMP)
	$(BIN)/python -m pytest -m "not cluster"

test-cluster: $(STAMP)
	$(BIN)/python -m pytest -m cluster

test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check poaql_dist tests
	$(BIN)/ruff format --check poaql_dist tests
	$(BIN)/mypy

format: $(STAMP)
	$(BIN)/ruff format poaql_dist tests
	$(BIN)/ruff check --fix poaql_dist tests

bench: $(STAMP)
	$(BIN)/poaql bench env --json

# RESUME=runs/<name> continues a run instead of starting one.
train-local: $(STAMP)
ifdef RESUME
	$(BIN)/poaql train --resume $(RESUME) --workers $(WORKERS) --learners $(LEARNERS) $(ARGS)
else
	$(BIN)/poaql train --config $(CONFIG) --workers $(WORKERS) --learners $(LEARNERS) $(ARGS)
endif

# The paper's experiment (poaql experiment paper --help): BUDGET=1 gives every method 120 min of
# training; BUDGET=0.25 a quicker look. Run it again to continue where it stopped.
BUDGET   ?= 1
PARALLEL ?= 1
reproduce: $(STAMP)
	$(BIN)/poaql experiment paper --budget $(BUDGET) --parallel $(PARALLEL)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
