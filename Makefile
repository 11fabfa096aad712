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

# Disk: the CUDA torch stack that lerobot 0.4.4 pulls is 4.1 GB of wheels and ~7 GB installed (the
# whole venv is 9.2 GB). One `pip install -e .` keeps every downloaded wheel (and a cached copy) until
# it ends: ~13 GB, ~17 GB with the cache (from the wheel sizes); CI once died of ENOSPC mid-install.
# So the big wheels go in first, one pip run each, without pip's cache: the peak measured 9.6 GB.
# Versions come from requirements.lock (the set the tests last passed on, resolved on Linux x86_64,
# where those wheels exist; elsewhere the loop is skipped and the lock only constrains).
PIP_INSTALL := $(BIN)/pip install --no-cache-dir --disable-pip-version-check
NEED_GB := 10

$(STAMP): pyproject.toml plugins/lerobot_robot_marvin/pyproject.toml requirements.lock
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (Python 3.11) on PATH"; exit 1; }
	@free=$$(df -Pk . | awk 'NR==2 {print int($$4 / 1048576)}'); [ "$$free" -ge $(NEED_GB) ] || \
		echo "warning: $$free GB free here; installing .venv needs about $(NEED_GB) GB (CUDA torch wheels)" >&2
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP_INSTALL) --upgrade "pip>=24" >/dev/null
	@set -e; [ "$$(uname -sm)" = "Linux x86_64" ] || exit 0; \
	for req in $$(grep -E '^(nvidia-[a-z0-9-]+|triton|torch)==' requirements.lock); do \
		echo "pip install $$req"; $(PIP_INSTALL) --no-deps --quiet "$$req"; done
	$(PIP_INSTALL) -c requirements.lock -e ".[dev]"
	# LeRobot discovers third-party robots by distribution name (lerobot_robot_*): install the shim.
	$(PIP_INSTALL) --no-deps -e plugins/lerobot_robot_marvin
	touch $(STAMP)

setup: $(STAMP)

# ---- the main job, stage by stage (each target is also runnable alone) ------------------
synth: $(STAMP)
	$(BIN)/umibridge synth --scale $(SCALE) --seed $(SEED) --out $(OUT)/raw --overwrite

datasets: $(STAMP)
	$(BIN)/umibridge convert all --src $(OUT)/raw --out $(OUT)/datasets --executor.workers $(WORKERS)

features: $(STAMP)
	$(BIN)/umibridge features --datasets $(OUT)/datasets --model tiny --out $(OUT)/features

pairs: $(STAMP)
	$(BIN)/umibridge pair --datasets $(OUT)/datasets --features $(OUT)/features --out $(OUT)/pairs \
		--ground_truth $(OUT)/raw/ground_truth
	$(BIN)/umibridge filter --datasets $(OUT)/datasets --out $(OUT)/filter \
		--ground_truth $(OUT)/raw/ground_truth

lam: $(STAMP)
	$(BIN)/umibridge train-lam --config_path pipelines/lam_cpu_small.yaml --features $(OUT)/features \
		--datasets $(OUT)/datasets --pairs $(OUT)/pairs --filter $(OUT)/filter --out $(OUT)/lam \
		--seed $(SEED) --threads 1 --overwrite true

# Stage 1 and 2 targets retrain on each call (--overwrite true): a trainer refuses an --out that holds a run.
# Stage 2 (needs `make lam`): the tiny SmolVLA on hifi_umi + marvin for 300 updates with the Stage 1 teacher.
policy: $(STAMP)
	$(BIN)/umibridge train-policy --config_path pipelines/policy_demo.yaml --teacher $(OUT)/lam \
		--data.datasets $(OUT)/datasets --data.features $(OUT)/features --data.filter $(OUT)/filter \
		--out $(OUT)/policy --seed $(SEED) --overwrite true

publish: $(STAMP)
	$(BIN)/umibridge publish $(OUT)/datasets/hifi_umi --repo-id local/umibridge-demo-hifi-umi --dry-run

demo: $(STAMP)
	$(BIN)/umibridge demo --scale $(SCALE) --seed $(SEED) --out $(OUT) --workers $(WORKERS)

test: $(STAMP)
	$(BIN)/python -m pytest -q

# Every bench runs even when one fails (an impossible ratio, a crash); the failed ones are listed at the end.
bench: $(STAMP)
	@mkdir -p outputs/bench
	@failed=""; for b in benchmarks/bench_*.py; do echo "== $$b"; \
		$(BIN)/python $$b || failed="$$failed $$(basename $$b .py)"; done; \
	if [ -n "$$failed" ]; then echo "make bench: failed:$$failed" >&2; exit 1; fi

lint: $(STAMP)
	$(BIN)/ruff check umibridge tests pipelines benchmarks

lock: $(STAMP)
	$(BIN)/pip freeze --exclude-editable > requirements.lock

clean:
	rm -rf outputs
