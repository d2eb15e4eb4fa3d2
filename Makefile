# One-command setup: `make run` and `make test` create .venv on first use and are quick afterwards.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# the default filter's numba kernels, compiled once into this checkout's cache (again after kernel edits)
WARM   := $(VENV)/.kernels-warm
KERNEL_SRC := $(wildcard estimator/*.py estimator/*/*.py)
ARGS   ?=

.PHONY: run test lint bench soak clean clean-cache setup

setup: $(STAMP) $(WARM)

$(STAMP): pyproject.toml Makefile
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	$(BIN)/python -m pip install --quiet --no-deps 'MAVProxy~=1.8.75'   # headless peer for tests; see pyproject.toml
	@touch $(STAMP)

$(WARM): $(STAMP) $(KERNEL_SRC)
	$(BIN)/python -m tools.compile_notice eskf float64
	@touch $(WARM)

run: setup
	$(BIN)/kfsitl run $(ARGS)

test: setup
	$(BIN)/python -m pytest $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports

bench: $(STAMP)
	$(BIN)/kfsitl bench kernels

# issue 17's soak: an hour of simulated flight per dtype (float32, then float64), checked each simulated second;
# a few minutes of CPU; not part of `make test` (tests/test_soak.py is its 2-minute version)
SOAK_MINUTES ?= 60
soak: setup
	@mkdir -p runs
	$(BIN)/kfsitl soak --minutes $(SOAK_MINUTES) --dtype both --json runs/soak.json

clean-cache:
	find . -path ./.venv -prune -o -name '*.nbi' -print -o -name '*.nbc' -print | xargs rm -f
	rm -rf .numba_cache
	rm -f $(WARM)

clean: clean-cache
	rm -rf $(VENV) runs .pytest_cache
