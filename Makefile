# adaptlps: the user-facing verbs. `make demo` runs the main job, `make test` the tests;
# both set up .venv first on a fresh machine.
VENV    ?= .venv
BIN     := $(VENV)/bin
PY      := $(BIN)/python
SETUP   := $(VENV)/.adaptlps-installed
SRC     ?= kitti
TGT     ?= nuscenes
DATASET ?= nuscenes
WORKERS ?= 2
SHARDS  ?= shards
RUNS    ?= runs
# Dataset names of pipelines.toml that are the synthetic demo worlds (generated on demand).
DEMO_NAMES := kitti nuscenes pandaset
MATCHED_NAMES := kitti-as-nuscenes kitti-as-pandaset nuscenes-as-pandaset

.PHONY: setup install demo demo-data demo-data-matched virtual-scans shards train info test test-all lint format \
        benchmark benchmark-quick clean-cache clean

setup install: $(SETUP)
$(SETUP): pyproject.toml scripts/setup.sh
	scripts/setup.sh $(VENV)

# The main job on the embedded default (the synthetic demo world); see README.md.
demo: $(SETUP)
	scripts/demo.sh

# Synthetic demo datasets (SemanticKITTI/hdl64 suburban, nuScenes/hdl32 urban, PandaSet/pandar64).
demo-data: $(SETUP)
	scripts/demo-data.sh

# ... and the three sensor-matched controls (a source's worlds recorded by a target's sensor).
demo-data-matched: $(SETUP)
	scripts/demo-data.sh --sensor-matched

# Virtual scans of SRC rendered as TGT, plus target and source shards (names: pipelines.toml).
virtual-scans: $(SETUP) $(if $(filter $(DEMO_NAMES),$(SRC) $(TGT)),demo-data)
	$(BIN)/adaptlps-preprocess virtual-scans --src $(SRC) --tgt $(TGT) --workers $(WORKERS)

shards: $(SETUP) $(if $(filter $(DEMO_NAMES),$(DATASET)),demo-data) \
        $(if $(filter $(MATCHED_NAMES),$(DATASET)),demo-data-matched)
	$(BIN)/adaptlps-preprocess shards --dataset $(DATASET) --workers $(WORKERS)

# The paper's tables on synthetic pairs -> reports/benchmark.md (~4-5 h on 2 cores; pairs and
# scale in pipelines.toml [benchmark]); the quick variant: one pair, one seed, <= 20 min.
benchmark: $(SETUP)
	$(BIN)/adaptlps-benchmark run --workers $(WORKERS)

benchmark-quick: $(SETUP)
	$(BIN)/adaptlps-benchmark run --quick --workers $(WORKERS)

info: $(SETUP)
	$(BIN)/adaptlps-preprocess info --format semantickitti ../shared/data/real/semantickitti
	$(BIN)/adaptlps-preprocess info --format nuscenes ../shared/data/real/nuscenes
	$(BIN)/adaptlps-preprocess info --format pandaset ../shared/data/real/pandaset

test: $(SETUP)
	$(BIN)/python -m pytest -q

test-all: $(SETUP)
	$(BIN)/python -m pytest -q -m "slow or not slow"

lint: $(SETUP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(SETUP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean-cache:
	rm -rf cache

clean: clean-cache
	rm -rf $(SHARDS) $(RUNS) data/demo
