# vertiplan — every target creates .venv when it is missing, installing exactly the versions in
# requirements.lock (the versions CI tests). `make lock` regenerates the lock from pyproject.toml.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# torch is installed first and pinned: this CPU build lies on disk; a bare "torch" would pull a
# multi-GB CUDA build. The lock records it as torch==$(TORCH)+cpu.
TORCH := 2.13.0
PIP := $(BIN)/pip install -q --disable-pip-version-check
# this machine's pip config names an index folder that may be absent; drop only that notice
QUIET := 2>&1 | { grep -v "is ignored: it is neither" || true; }
SHELL := /bin/bash
.SHELLFLAGS := -o pipefail -c

.PHONY: demo test bench results lint setup lock clean

$(STAMP): pyproject.toml requirements.lock
	@echo "==> venv $(VENV)"
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	@echo "==> torch==$(TORCH) (CPU build)"
	@$(PIP) torch==$(TORCH) $(QUIET)
	@echo "==> locked dependencies (requirements.lock)"
	@$(PIP) -r requirements.lock $(QUIET)
	@echo "==> vertiplan (editable)"
	@# -qq: setuptools prints a multi-line notice for every editable install of a package-dir mapping
	@$(PIP) -q --no-deps --no-build-isolation -e . $(QUIET)
	@$(BIN)/python -c "import vertiplan, vertiplan.planners, vertiplan.models" || (echo "install failed"; exit 1)
	@touch $(STAMP)

setup: $(STAMP)

# verticoder-latent-mppi in real time (the robot drives on while the planner thinks); the exact
# VertiCoder rollout: `vertiplan demo --planner verticoder-mppi` (seconds a plan on a 2-core CPU)
demo: $(STAMP)
	$(BIN)/vertiplan demo --seed 0

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 -q

bench: $(STAMP)
	$(BIN)/vertiplan bench --quick

# docs/RESULTS.md from the committed benchmarks/results/ (JSON + recorded.md)
results: $(STAMP)
	$(BIN)/python benchmarks/results_page.py

# ruff (style, and C901: cyclomatic complexity <= 15), no function over 80 lines, no function-local
# import (but optional heavy dependencies, the CLI and `# lazy:` ones), the import layers
lint: $(STAMP)
	$(BIN)/ruff check vertiplan planners models benchmarks tests scripts
	$(BIN)/ruff format --check vertiplan planners models benchmarks tests scripts
	$(BIN)/python scripts/check_function_length.py
	$(BIN)/python scripts/check_local_imports.py
	scripts/lint_imports.sh $(BIN)

# Regenerate requirements.lock from pyproject.toml's ranges (pip-tools, resolving like pip does, so
# torch resolves to the CPU build on disk). Upgrade one package on purpose with
#   make lock LOCK_ARGS="--upgrade-package mujoco==4.1.0"
lock: $(STAMP)
	@echo "torch==$(TORCH)" > $(VENV)/torch-pin.txt
	$(BIN)/pip-compile -q --extra dev --extra ray --extra tune --strip-extras --allow-unsafe --no-emit-find-links \
		--no-emit-index-url -c $(VENV)/torch-pin.txt $(LOCK_ARGS) -o requirements.lock pyproject.toml

clean:
	rm -rf $(VENV) build dist *.egg-info
