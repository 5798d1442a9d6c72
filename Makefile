# fdl: the user's entry points. `make help` lists them.
SHELL := /bin/bash
.DEFAULT_GOAL := help

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH_VERSION ?= 2.13.0
TASK ?= usb_insertion
PROFILE ?= smoke
EPISODES ?= 20
WORKERS ?= 2
VARIANT ?= default
DATA_DIR ?= data
OUT_DIR ?= outputs
export MUJOCO_GL ?= egl

STAMP := $(VENV)/.installed

.PHONY: help install test test-slow lint data demo bench experts stage1 stage2 stage3 sweep clean

help: ## list the targets
	@grep -E '^[a-z0-9-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-10s %s\n", $$1, $$2}'
	@echo "  variables: TASK=$(TASK) PROFILE=$(PROFILE) EPISODES=$(EPISODES) WORKERS=$(WORKERS) VARIANT=$(VARIANT)"
	@echo "             ARGS='overlays or key=value overrides passed to fdl train'"

install: $(STAMP) ## create .venv and install fdl (CPU torch first, so no CUDA build is pulled)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install --quiet torch==$(TORCH_VERSION)
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@

test: $(STAMP) ## the fast test suite (under 10 minutes on 2 cores)
	$(BIN)/pytest -q

test-slow: $(STAMP) ## the slow and simulation-heavy tests
	$(BIN)/pytest -q -m "slow or sim"

lint: $(STAMP) ## ruff
	$(BIN)/ruff check .

data: $(STAMP) ## collect demonstrations: make data TASK=usb_insertion EPISODES=20
	$(BIN)/fdl collect --task $(TASK) --episodes $(EPISODES) --variant $(VARIANT) --workers $(WORKERS) \
		--out $(DATA_DIR)/$(TASK)-$(VARIANT)

experts: $(STAMP) ## expert and blind-expert success on every task (EPISODES per task)
	$(BIN)/fdl experts --task all --episodes $(EPISODES) --workers $(WORKERS) --json
	$(BIN)/fdl experts --task all --episodes $(EPISODES) --workers $(WORKERS) --blind --json

demo: $(STAMP) ## collect a small dataset for TASK and write an inspection plot
	$(BIN)/fdl collect --task $(TASK) --episodes 4 --workers $(WORKERS) --out $(OUT_DIR)/demo/$(TASK)
	$(BIN)/fdl inspect $(OUT_DIR)/demo/$(TASK) --episode 0 --plot $(OUT_DIR)/demo/$(TASK).png
	@echo "plot: $(OUT_DIR)/demo/$(TASK).png"

stage1: $(STAMP) ## train the temporal teacher: make stage1 PROFILE=smoke TASK=usb_insertion (collects data first)
	$(BIN)/fdl train stage1 $(PROFILE) tasks/$(TASK) $(ARGS)

stage2: $(STAMP) ## train the force-agnostic mode (runs stage 1 first if unfinished)
	$(BIN)/fdl train stage2 $(PROFILE) tasks/$(TASK) $(ARGS)

stage3: $(STAMP) ## extract paired targets and train the correction student (stages 1-2 first if unfinished)
	$(BIN)/fdl train stage3 $(PROFILE) tasks/$(TASK) $(ARGS)

sweep: $(STAMP) ## Optuna study over beta, lambda_delay (resumable): make sweep PROFILE=smoke TRIALS=3
	$(BIN)/fdl sweep $(or $(SWEEP),sweeps/beta_lambda.yaml) $(PROFILE) tasks/$(TASK) $(ARGS) $(if $(TRIALS),--trials $(TRIALS))

bench: $(STAMP) ## simulator benchmarks (JSON)
	$(BIN)/fdl bench sim --json

clean: ## remove outputs (keeps data and .venv)
	rm -rf $(OUT_DIR) runs
