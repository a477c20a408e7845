# The two commands of the README:
#   make run    create .venv, install, and run `pipeline run all` on params.yaml's environment
#   make test   create .venv, install with the test extra, and run the test suite
# Both are idempotent: the venv is (re)installed only when pyproject.toml changes.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test venv bench

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

run: $(STAMP)
	$(BIN)/pipeline run all

# two test processes (pytest-xdist): a test mostly waits on the pipeline's subprocesses,
# so one process left a core idle (measured: 814 s in one process, 567 s in two)
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2

bench: $(STAMP)
	$(BIN)/python bench/plan_throughput.py
