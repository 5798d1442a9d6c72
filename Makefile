# fdl: the user's entry points. `make help` lists them.
SHELL := /bin/bash
.DEFAULT_GOAL := help

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# every distribution of the venv at an exact version with its hashes (pip-tools; README "Install")
LOCK := requirements.lock
# the same with the ray extra (make test-ray)
RAY_LOCK := requirements-ray.lock
# the torch build the lock holds (the CPU build): make lock keeps it unless TORCH_VERSION= names another
TORCH_VERSION ?= $(shell sed -n 's/^torch==\([^ ]*\).*/\1/p' $(LOCK))
LOCK_TOOLS := .venv-lock
LATEST_VENV := .venv-latest
LEROBOT_VENV := .venv-lerobot
TASK ?= usb_insertion
PROFILE ?= smoke
EPISODES ?= 20
WORKERS ?= 2
VARIANT ?= default
OUT_DIR ?= outputs
IMAGE_SIZE ?= 64
RUN_ROOT ?= runs
DATA_ROOT ?= data
TRIALS ?=
TASKS ?=
METHODS ?= full temporal_teacher reference_only
LATENCIES ?=
SECONDS ?= 30
DELAY ?=
DEMO_TRIALS ?= 20
DEMO_PROFILE ?= demo
# the demo's task: where the demo profile shows the method working within 15 minutes (README "The two commands")
DEMO_TASK ?= plug_insertion
ROOTS = run.root=$(RUN_ROOT) data.root=$(DATA_ROOT)
DEMO_CONFIG = $(DEMO_PROFILE) tasks/$(DEMO_TASK) $(ROOTS) $(ARGS)
DEMO_OUT = $(RUN_ROOT)/demo/$(DEMO_TASK)-$(DEMO_PROFILE)
# collects (or finds) the dataset of a config and prints its directory
DATASET_PY = import sys; from fdl.config import compose, split_cli; from fdl.data.datamodule import ensure_dataset; \
	o, k = split_cli(sys.argv[1:]); print(ensure_dataset(compose(o, k)))
# ablations, study-latency, study-unseen: the paper's tasks of that experiment (fdl.experiments) unless TASKS= or
# TASK= is given on the command line
CHOSEN_TASKS = $(or $(TASKS),$(if $(filter command line,$(origin TASK)),$(TASK)))
export MUJOCO_GL ?= egl

STAMP := $(VENV)/.installed
RAY_STAMP := $(VENV)/.installed-ray
LEROBOT_STAMP := $(LEROBOT_VENV)/.installed

.PHONY: help install lock graph paper table2 latency unseen test test-latest test-numerics test-slow test-ray test-lerobot lint data demo bench experts stage1 stage2 stage3 sweep clean
.PHONY: eval report ablations study-latency study-unseen realtime

help: ## list the targets
	@grep -E '^[a-z0-9-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-14s %s\n", $$1, $$2}'
	@echo "  variables: TASK=$(TASK) PROFILE=$(PROFILE) EPISODES=$(EPISODES) WORKERS=$(WORKERS) VARIANT=$(VARIANT)"
	@echo "             ARGS='overlays or key=value overrides passed to fdl train'"
	@echo "             RUN_ROOT=$(RUN_ROOT) DATA_ROOT=$(DATA_ROOT) (run.root / data.root of demo, eval, ablations, study-*)"
	@echo "             TRIALS= trials per method and task (eval, ablations, study-*; Optuna trials for sweep)"
	@echo "             TASKS='t1 t2' (ablations, study-*, paper) METHODS='$(METHODS)' (eval) LATENCIES='0 0.1 0.2' (study-latency)"
	@echo "             TABLES='$(TABLES)' SEEDS='$(SEEDS)' ONLY_METHODS= KEEP_STALE=1 (paper, table2, latency, unseen; DRY_RUN=1: plan only)"
	@echo "             RECORD=1 (ablations, study-*: also write the committed records under results/)"
	@echo "             DEMO_TASK=$(DEMO_TASK) DEMO_PROFILE=$(DEMO_PROFILE) DEMO_TRIALS=$(DEMO_TRIALS) (demo) DRY_RUN=1 (ablations: print the matrix only)"
	@echo "             SECONDS=$(SECONDS) DELAY=0.19 (realtime: run length; emulated reference latency, s)"
	@echo "             TORCH_VERSION=$(TORCH_VERSION) UPGRADE=1 (lock: the torch build; move every pin to the newest allowed)"

install: $(STAMP) ## create .venv from requirements.lock (exact versions and hashes, CPU torch) and install fdl

# --no-deps: the lock is the whole environment, resolved already; pip check proves it is consistent
$(STAMP): pyproject.toml $(LOCK)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --require-hashes --no-deps -r $(LOCK)
	$(BIN)/pip install --quiet --no-deps --no-build-isolation -e .
	$(BIN)/pip check
	touch $@

COMPILE = $(LOCK_TOOLS)/bin/pip-compile --quiet --generate-hashes --strip-extras --unsafe-package fdl \
	--no-emit-find-links --no-emit-index-url --no-emit-trusted-host $(if $(UPGRADE),--upgrade) \
	--constraint $(LOCK_TOOLS)/torch.txt

lock: ## re-resolve both locks from pyproject.toml's ranges (keeps pins that still fit; UPGRADE=1: newest)
	@test -n "$(TORCH_VERSION)" || { echo "no torch pin in $(LOCK): name the build, make lock TORCH_VERSION=2.13.0+cpu"; exit 2; }
	test -x $(LOCK_TOOLS)/bin/pip-compile || { $(PYTHON) -m venv $(LOCK_TOOLS) && $(LOCK_TOOLS)/bin/pip install --quiet pip-tools==7.7.0; }
	echo "torch==$(TORCH_VERSION)" > $(LOCK_TOOLS)/torch.txt
	$(COMPILE) --extra dev --extra onnx --extra lerobot --output-file $(LOCK) pyproject.toml
	$(COMPILE) --extra dev --extra onnx --extra lerobot --extra ray --output-file $(RAY_LOCK) pyproject.toml

test: $(STAMP) ## the fast test suite (under 10 minutes on 2 cores)
	$(BIN)/pytest -q

test-numerics: $(STAMP) ## the tests that touch float kernels, on the AVX2 kernels (what an AVX2-only CPU runs)
	ATEN_CPU_CAPABILITY=avx2 MKL_ENABLE_INSTRUCTIONS=AVX2 $(BIN)/pytest -q -m "numerics and not slow and not sim and not ray and not lerobot"

# torch stays the lock's CPU build (a newer one from the index is a multi-GB CUDA build); everything else moves
test-latest: ## the fast suite in .venv-latest, every other dependency at the newest version its range allows
	test -x $(LATEST_VENV)/bin/python || $(PYTHON) -m venv $(LATEST_VENV)
	echo "torch==$(TORCH_VERSION)" > $(LATEST_VENV)/torch.txt
	$(LATEST_VENV)/bin/pip install --quiet --upgrade --upgrade-strategy eager --constraint $(LATEST_VENV)/torch.txt \
		-e '.[dev,onnx,lerobot]'
	$(LATEST_VENV)/bin/pip list --format=freeze | grep -i -E '^(mujoco|numpy|torch|lightning|scipy)=='
	$(LATEST_VENV)/bin/pytest -q

test-slow: $(STAMP) ## the slow and simulation-heavy tests
	$(BIN)/pytest -q -m "slow or sim"

$(RAY_STAMP): $(STAMP) $(RAY_LOCK)
	$(BIN)/pip install --quiet --require-hashes --no-deps -r $(RAY_LOCK)
	$(BIN)/pip check
	touch $@

test-ray: $(RAY_STAMP) ## the Ray backend's tests (installs the ray extra first; starts a local Ray of 2 CPUs)
	$(BIN)/pytest -q -m ray

# LeRobot's own reader, apart from fdl: lerobot-dataset (LeRobot's dataset code, import name ledataset, without
# lerobot's torch pin) with the lock's CPU torch, installed first and held by a constraint so that nothing pulls a
# CUDA build, and torchcodec 0.13, the newest release on PyPI built without CUDA (it decodes through the system's
# FFmpeg 4-7 libraries). tests/lerobot_reader.py says why no torchvision is installed.
LEROBOT_READER := lerobot-dataset==0.4.4 torchcodec==0.13.0

$(LEROBOT_STAMP): $(STAMP)
	test -x $(LEROBOT_VENV)/bin/python || $(PYTHON) -m venv $(LEROBOT_VENV)
	echo "torch==$(TORCH_VERSION)" > $(LEROBOT_VENV)/torch.txt
	$(LEROBOT_VENV)/bin/pip install --quiet --constraint $(LEROBOT_VENV)/torch.txt "torch==$(TORCH_VERSION)"
	$(LEROBOT_VENV)/bin/pip install --quiet --constraint $(LEROBOT_VENV)/torch.txt $(LEROBOT_READER)
	touch $@

test-lerobot: $(LEROBOT_STAMP) ## fdl's LeRobot export read by LeRobot's own LeRobotDataset (builds .venv-lerobot; needs FFmpeg's libraries)
	@ldconfig -p | grep -q 'libavcodec\.so' || { echo "torchcodec decodes through FFmpeg's shared libraries: install them (Debian: apt-get install ffmpeg)"; exit 2; }
	$(BIN)/pytest -q -s -m lerobot

graph: $(STAMP) ## print fdl's package graph layer by layer (tests/test_layers.py keeps it acyclic and downward)
	$(BIN)/python tests/test_layers.py

lint: $(STAMP) ## ruff
	$(BIN)/ruff check .

data: $(STAMP) ## collect demonstrations where training looks for them: make data TASK=usb_insertion EPISODES=20 IMAGE_SIZE=64
	$(BIN)/fdl collect --task $(TASK) --episodes $(EPISODES) --variant $(VARIANT) --workers $(WORKERS) \
		--image-size $(IMAGE_SIZE) --out $(DATA_ROOT)/$(TASK)-$(VARIANT)-$(IMAGE_SIZE)px

experts: $(STAMP) ## expert and blind-expert success on every task (EPISODES per task)
	$(BIN)/fdl experts --task all --episodes $(EPISODES) --workers $(WORKERS) --json
	$(BIN)/fdl experts --task all --episodes $(EPISODES) --workers $(WORKERS) --blind --json

demo: $(STAMP) ## whole pipeline, demo profile on DEMO_TASK (12-20 min, 2 cores; DEMO_PROFILE=smoke: 1 min): data, stages 1-3, 3 methods x DEMO_TRIALS trials
	@echo "== 1/5 $(DEMO_PROFILE) dataset of $(DEMO_TASK) (collected unless present) and an inspection plot"
	$(BIN)/python -c "$(DATASET_PY)" $(DEMO_CONFIG)
	mkdir -p "$(DEMO_OUT)/plots"
	$(BIN)/fdl inspect "$$($(BIN)/python -c "$(DATASET_PY)" $(DEMO_CONFIG))" --episode 0 --plot $(DEMO_OUT)/plots/dataset_episode0.png
	@echo "== 2/5 stage 1: temporal force-conditioned teacher"
	$(BIN)/fdl train stage1 $(DEMO_CONFIG)
	@echo "== 3/5 stage 2: force-agnostic mode"
	$(BIN)/fdl train stage2 $(DEMO_CONFIG)
	@echo "== 4/5 stage 3: paired targets and correction student"
	$(BIN)/fdl train stage3 $(DEMO_CONFIG)
	@echo "== 5/5 evaluation: full, temporal_teacher, reference_only; $(DEMO_TRIALS) paired trials each"
	$(BIN)/fdl eval $(DEMO_CONFIG) --methods full temporal_teacher reference_only --trials $(DEMO_TRIALS) \
		--workers $(WORKERS) --videos 1 --out $(DEMO_OUT)
	@echo "tables: $(DEMO_OUT)/tables.md"
	@ls -1 $(DEMO_OUT)/plots/*.png | sed 's/^/plot: /'
	@ls -1 $(DEMO_OUT)/videos/*.gif | sed 's/^/video: /'

stage1: $(STAMP) ## train the temporal teacher: make stage1 PROFILE=smoke TASK=usb_insertion (collects data first)
	$(BIN)/fdl train stage1 $(PROFILE) tasks/$(TASK) $(ROOTS) $(ARGS)

stage2: $(STAMP) ## train the force-agnostic mode (runs stage 1 first if unfinished)
	$(BIN)/fdl train stage2 $(PROFILE) tasks/$(TASK) $(ROOTS) $(ARGS)

stage3: $(STAMP) ## extract paired targets and train the correction student (stages 1-2 first if unfinished)
	$(BIN)/fdl train stage3 $(PROFILE) tasks/$(TASK) $(ROOTS) $(ARGS)

eval: $(STAMP) ## evaluate METHODS (trains what is missing): make eval PROFILE=smoke TASK=usb_insertion TRIALS=3
	$(BIN)/fdl eval $(PROFILE) tasks/$(TASK) $(ROOTS) $(ARGS) --methods $(METHODS) --workers $(WORKERS) \
		$(if $(TRIALS),--trials $(TRIALS))

# the tables of record (fdl.paper; docs/evaluation.md, "The tables of record"): every cell whose record is missing
# or stale is computed, a (table, task, model seed) group at a time, its records written as soon as it ends
RECORD_PROFILE ?= small
TABLES ?= table2 latency unseen
SEEDS ?= 0 1
PAPER = $(BIN)/fdl paper $(RECORD_PROFILE) $(ROOTS) trainer.threads=1 $(ARGS) --seeds $(SEEDS) \
	$(if $(TASKS),--tasks $(TASKS)) $(if $(ONLY_METHODS),--methods $(ONLY_METHODS)) --workers $(WORKERS) \
	$(if $(TRIALS),--trials $(TRIALS)) \
	$(if $(KEEP_STALE),--keep-stale) $(if $(DRY_RUN),--dry-run)
paper: $(STAMP) ## Tables II/III, Fig. 4 and Table V of record, resumable at the cell (TABLES= TASKS= SEEDS= DRY_RUN=1)
	$(PAPER) --tables $(TABLES)

table2 latency unseen: $(STAMP) ## one table of record (Table II/III, Fig. 4, Table V): make table2 TASKS=usb_insertion SEEDS=1
	$(PAPER) --tables $@

report: $(STAMP) ## RESULTS.md's tables and figures/ from the records under results/ (CHECK=1: only check the tables)
	$(BIN)/fdl report $(if $(CHECK),--check)

ablations: $(STAMP) ## every sec. 6 variant on the paper's 4 ablation tasks (or TASK=), resumable; Tables II, IV
	$(BIN)/fdl ablations --profile $(PROFILE) $(ROOTS) $(ARGS) $(if $(CHOSEN_TASKS),--tasks $(CHOSEN_TASKS)) --workers $(WORKERS) \
		$(if $(TRIALS),--trials $(TRIALS)) $(if $(DRY_RUN),--dry-run) $(if $(RECORD),--record)

study-latency: $(STAMP) ## success and peak force vs added reference latency, ForceDelta, the Temporal Teacher, rtc, rtc_trained, a2c2 (usb, plug insertion)
	$(BIN)/fdl study latency $(PROFILE) $(ROOTS) $(ARGS) $(if $(CHOSEN_TASKS),--tasks $(CHOSEN_TASKS)) --workers $(WORKERS) \
		$(if $(TRIALS),--trials $(TRIALS)) $(if $(LATENCIES),--latencies $(LATENCIES)) $(if $(RECORD),--record)

study-unseen: $(STAMP) ## Table V: trained on default objects, run on unseen ones (usb, object flipping, biman. wiping)
	$(BIN)/fdl study unseen $(PROFILE) $(ROOTS) $(ARGS) $(if $(CHOSEN_TASKS),--tasks $(CHOSEN_TASKS)) \
		--workers $(WORKERS) $(if $(TRIALS),--trials $(TRIALS)) $(if $(RECORD),--record)

sweep: $(STAMP) ## Optuna study over beta, lambda_delay (resumable): make sweep PROFILE=smoke TRIALS=3
	$(BIN)/fdl sweep $(or $(SWEEP),sweeps/beta_lambda.yaml) $(PROFILE) tasks/$(TASK) $(ARGS) $(if $(TRIALS),--trials $(TRIALS))

realtime: $(STAMP) ## the method on the wall clock (after make stage3): SECONDS on PROFILE's TASK model, DELAY=0.19 s
	$(BIN)/fdl deploy realtime $(PROFILE) tasks/$(TASK) $(ROOTS) $(ARGS) --seconds $(SECONDS) --json \
		$(if $(DELAY),--reference-delay-s $(DELAY))

bench: $(STAMP) ## benchmarks (JSON): simulator, teacher, student, deployment
	$(BIN)/fdl bench sim --json
	$(BIN)/fdl bench teacher --json
	$(BIN)/fdl bench student --json
	$(BIN)/fdl bench deploy --json

clean: ## remove outputs (keeps data and .venv)
	rm -rf $(OUT_DIR) $(RUN_ROOT)
