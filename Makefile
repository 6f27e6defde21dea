# One entry point for setup, tests, demo, benchmarks and evaluation.
# Every target sets itself up: a fresh clone needs only `make demo` or `make test`.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TORCH_CPU_INDEX ?= https://download.pytorch.org/whl/cpu
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export TOKENIZERS_PARALLELISM := false

.PHONY: setup test demo demo-local bench eval lint clean

$(STAMP): pyproject.toml constraints.txt
	@command -v $(PY) >/dev/null 2>&1 || { echo "need $(PY) on PATH"; exit 1; }
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch is pinned and installed first so nothing can pull a CUDA build: the CPU build from the configured
	# index when it offers one (a local mirror of CPU wheels), else from PyTorch's CPU index
	if $(BIN)/pip install --dry-run --ignore-installed --no-deps --report - -q torch==2.13.0 2>/dev/null \
	    | grep -q '"version": "2.13.0+cpu"'; then \
	  $(BIN)/pip install -q torch==2.13.0; \
	else \
	  $(BIN)/pip install -q torch==2.13.0 --index-url $(TORCH_CPU_INDEX); \
	fi
	# every library at the version the published results were measured with (constraints.txt)
	# the core and every extra: the sim, the drone gateway, the model backends, Ray for eval, the test tools
	$(BIN)/pip install -q -c constraints.txt -e '.[sim,drone,models,cluster,dev]'
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check shared services tests
	$(BIN)/python -m pytest -q

demo: $(STAMP)
	$(BIN)/goalvlm run --agents 2 --episodes 1 --max-subtasks 2 --out runs/demo

demo-local: $(STAMP)
	$(BIN)/goalvlm demo --agents 2 --subtasks 3 --out runs/demo-local

bench: $(STAMP)
	$(BIN)/goalvlm bench --json

eval: $(STAMP)
	$(BIN)/goalvlm eval --split val --episodes 50 --agents 2 --workers 2 --out runs/val-goalvlm-n2

lint: $(STAMP)
	# the code is wrapped by hand at 120 columns (pyproject's ruff settings); ruff's formatter is not its style
	$(BIN)/ruff check shared services tests

clean:
	rm -rf $(VENV) runs .pytest_cache
