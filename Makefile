# asabench: set-up, tests, suites and report. `make help` lists the targets.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
RESULTS ?= results
SUITE ?= suites/smoke.toml

.PHONY: help install lock test test-fast smoke quick paper stability stability-tanh report wheelhouse bench-cpu clean

help:
	@echo "make install     create $(VENV) and install asabench with its pinned dependencies (constraints.txt)"
	@echo "make lock        rewrite constraints.txt from what $(VENV) holds (after changing pyproject.toml)"
	@echo "make test        run the test suite (CPU, tiny configurations)"
	@echo "make smoke       sweep + report on suites/smoke.toml (CPU, a few minutes)"
	@echo "make quick       sweep + report on suites/quick.toml (one GPU: ~21 min on an H200)"
	@echo "make paper       sweep + report on suites/paper.toml (the paper's full protocol)"
	@echo "make stability   sweep + report on suites/stability.toml (10 seeds of ppo, nhybrid, asa; one GPU)"
	@echo "make stability-tanh  the same with the squashed-policy entropy estimator (its own results folder)"
	@echo "make report      regenerate the report from the registry in RESULTS=$(RESULTS)"
	@echo "make wheelhouse  wheels for an offline GPU machine, into ./wheelhouse"
	@echo "make bench-cpu   the speed harness at CPU scale"
	@echo "make clean       remove caches and build outputs (never the registry)"

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# constraints.txt pins every package, transitive ones included, so a fresh clone installs what CI
# passed with; pyproject.toml keeps the ranges a user's own environment may resolve within.
install: $(BIN)/python
	$(BIN)/pip install -q -c constraints.txt -e '.[dev,ray]'
	$(BIN)/asabench --help > /dev/null && echo "installed: $(BIN)/asabench"

# Test processes (pytest-xdist). Whole files go to one process, so a module's trained fixture is
# built once; 2 made the suite 1.5x faster on the 2-core CI machine (compiling is single-threaded).
TEST_WORKERS ?= 2
PYTEST = $(BIN)/python -m pytest -q -ra -n $(TEST_WORKERS) --dist loadfile

test:
	$(PYTEST)

test-fast:
	$(PYTEST) -m "not slow"

smoke:
	$(BIN)/asabench sweep suites/smoke.toml --results $(RESULTS)/smoke
	$(BIN)/asabench report --results $(RESULTS)/smoke --suite suites/smoke.toml --out $(RESULTS)/smoke/report

quick:
	$(BIN)/asabench sweep suites/quick.toml --results $(RESULTS)/quick
	$(BIN)/asabench report --results $(RESULTS)/quick --suite suites/quick.toml --out $(RESULTS)/quick/report

paper:
	$(BIN)/asabench sweep suites/paper.toml --results $(RESULTS)/paper
	$(BIN)/asabench report --results $(RESULTS)/paper --suite suites/paper.toml --out $(RESULTS)/paper/report

stability:
	$(BIN)/asabench sweep suites/stability.toml --results $(RESULTS)/stability
	$(BIN)/asabench report --results $(RESULTS)/stability --suite suites/stability.toml --out $(RESULTS)/stability/report

stability-tanh:
	$(BIN)/asabench sweep suites/stability-tanh.toml --results $(RESULTS)/stability-tanh
	$(BIN)/asabench report --results $(RESULTS)/stability-tanh --suite suites/stability-tanh.toml --out $(RESULTS)/stability-tanh/report

report:
	$(BIN)/asabench report --results $(RESULTS) --out $(RESULTS)/report

lock: $(BIN)/python
	{ echo "# Every package \`make install\` installs, at the versions CI last passed with (pip freeze of its venv)."; \
	  echo "# Regenerate with \`make lock\` after changing pyproject.toml; pyproject keeps the ranges, this file the exact set."; \
	  $(BIN)/pip freeze --exclude-editable --disable-pip-version-check; } > constraints.txt

wheelhouse:
	bash tools/wheelhouse.sh

bench-cpu:
	$(BIN)/asabench bench --scale cpu --tasks PendulumSwingup --methods ppo,asa --seeds 1,2 --grid-size 2 --grid-episodes 4 --grid-seeds 2

clean:
	rm -rf build dist *.egg-info .pytest_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
