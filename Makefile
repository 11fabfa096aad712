# umibridge: `make demo` runs the whole pipeline on the synthetic world; `make test` runs the tests.
# Both create the virtual environment themselves (re-installed only when pyproject.toml changes).
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SCALE ?= small
SEED ?= 0
OUT ?= outputs/demo
WORKERS ?= 2
export HF_HUB_OFFLINE ?= 1
export TOKENIZERS_PARALLELISM ?= false

.PHONY: setup demo test bench lint lock synth datasets features pairs lam policy publish clean

$(STAMP): pyproject.toml plugins/lerobot_robot_marvin/pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (Python 3.11) on PATH"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade "pip>=24" >/dev/null
	$(BIN)/pip install -e ".[dev]"
	# LeRobot discovers third-party robots by distribution name (lerobot_robot_*): install the shim.
	$(BIN)/pip install --no-deps -e plugins/lerobot_robot_marvin
	touch $(STAMP)

setup: $(STAMP)

# ---- the main job, stage by stage (each target is also runnable alone) ------------------
synth: $(STAMP)
	$(BIN)/umibridge synth --scale $(SCALE) --seed $(SEED) --out $(OUT)/raw --overwrite --report $(OUT)/report.json

datasets: $(STAMP)
	$(BIN)/umibridge convert all --raw $(OUT)/raw --out $(OUT)/datasets --workers $(WORKERS) --report $(OUT)/report.json

features: $(STAMP)
	$(BIN)/umibridge features --datasets $(OUT)/datasets --model tiny --out $(OUT)/features --report $(OUT)/report.json

pairs: $(STAMP)
	$(BIN)/umibridge pair --datasets $(OUT)/datasets --features $(OUT)/features --out $(OUT)/pairs \
		--ground_truth $(OUT)/raw/ground_truth --report $(OUT)/report.json
	$(BIN)/umibridge filter --datasets $(OUT)/datasets --out $(OUT)/filter \
		--ground_truth $(OUT)/raw/ground_truth --report $(OUT)/report.json

lam: $(STAMP)
	@echo "lam: Stage 1 trainer not implemented yet (no issue filed); see README 'Status'"

policy: $(STAMP)
	@echo "policy: Stage 2 trainer not implemented yet (no issue filed); see README 'Status'"

publish: $(STAMP)
	$(BIN)/umibridge publish $(OUT)/datasets/hifi_umi --repo-id local/umibridge-demo-hifi-umi --dry-run

demo: $(STAMP)
	$(BIN)/umibridge demo --scale $(SCALE) --seed $(SEED) --out $(OUT) --workers $(WORKERS)

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	@mkdir -p outputs/bench
	@set -e; for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b; done

lint: $(STAMP)
	$(BIN)/ruff check umibridge tests pipelines benchmarks

lock: $(STAMP)
	$(BIN)/pip freeze --exclude-editable > requirements.lock

clean:
	rm -rf outputs
