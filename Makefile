# Two commands on a fresh machine: `make demo` and `make test`. Each installs what it needs.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1

.PHONY: demo test lint format install bench-collect bench-tracking clean

install: $(STAMP)

$(STAMP): pyproject.toml scripts/install_system_deps.sh
	bash scripts/install_system_deps.sh
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip >/dev/null
	# The CPU wheel of torch on this machine's disk; installed first so no dependency pulls CUDA.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/anytraj collect --suite mw3 --episodes-per-task 4 --labeled-per-task 2 \
		--out data/demo/mw3.h5 --workers 2 --overwrite
	$(BIN)/anytraj info data/demo/mw3.h5
	$(BIN)/anytraj annotate data/demo/mw3.h5 --tracker sim --workers 2 --overwrite
	$(BIN)/anytraj viz tracks data/demo/mw3.h5 --episode 0 --view agentview --out data/demo/tracks_agentview.mp4

test: $(STAMP)
	$(BIN)/ruff check src tests
	$(BIN)/ruff format --check src tests
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check src tests

format: $(STAMP)
	$(BIN)/ruff format src tests
	$(BIN)/ruff check --fix src tests

bench-collect: $(STAMP)
	$(BIN)/anytraj bench collect

bench-tracking: $(STAMP)
	$(BIN)/anytraj bench tracking --dataset data/mw10.h5

clean:
	rm -rf $(VENV) data/demo .pytest_cache .ruff_cache
