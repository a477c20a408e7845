# The two commands of the README:
#   make run    create .venv, install, and run `pipeline run all` on params.yaml's environment
#   make test   create .venv, install with the test extra, and run the test suite
# Both are idempotent: the venv is (re)installed only when pyproject.toml or constraints.txt
# changes. Both install the locked versions of constraints.txt (dvc.lock's hashes were made
# with them); `make lock` writes that file afresh from pyproject.toml's ranges.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test venv bench lock

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[test]'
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

# the newest versions that pyproject.toml's ranges allow, in a venv of their own, frozen
# into constraints.txt (its header kept); then `make run` and commit dvc.lock with it
lock:
	rm -rf .lock-venv
	$(PY) -m venv .lock-venv
	.lock-venv/bin/python -m pip install --quiet --upgrade pip
	.lock-venv/bin/python -m pip install --quiet -e '.[test]'
	grep '^#' constraints.txt > constraints.txt.new
	.lock-venv/bin/python -m pip freeze --all --exclude-editable | grep -v '^pip==' >> constraints.txt.new
	mv constraints.txt.new constraints.txt
	rm -rf .lock-venv
