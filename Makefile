# umibridge: `make demo` runs the whole pipeline on the synthetic world; `make test` runs the tests.
# Both create the virtual environment themselves (re-installed only when pyproject.toml changes).
# LeRobot 0.7 needs Python >= 3.12: the first such interpreter on PATH, else pyenv's oldest 3.12+
# (3.12 is what the lock was resolved on).
# Override with `make PYTHON=/path/to/python3.12`.
ifndef PYTHON
PYTHON := $(shell for py in python3.12 python3.13 python3; do \
	command -v $$py >/dev/null 2>&1 && $$py -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null \
	&& { command -v $$py; exit 0; }; done; \
	root=$$(pyenv root 2>/dev/null || echo $$HOME/.pyenv); \
	for py in $$(ls -d $$root/versions/3.1[2-9]*/bin/python3 2>/dev/null | sort -V); do \
	$$py -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null && { echo $$py; exit 0; }; done)
endif
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SCALE ?= small
SEED ?= 0
OUT ?= outputs/demo
WORKERS ?= 2
export HF_HUB_OFFLINE ?= 1
export TOKENIZERS_PARALLELISM ?= false

.PHONY: setup demo test bench lint lock synth datasets features encoder pairs lam policy publish clean

# Disk and time (measured on a 2-core box, Python 3.12.1, LeRobot 0.7.1): the CUDA torch stack is ~4 GB
# of wheels; the whole venv is ~6.5 GB and installs in ~3 min from PyPI. One `pip install -e .` keeps
# every downloaded wheel (and a cached copy) until it ends (CI once died of ENOSPC mid-install), so
# the big wheels go in first, one pip run each, without pip's cache.
# Versions come from requirements.lock (the set the tests last passed on, resolved on Linux x86_64,
# where those wheels exist; elsewhere the loop is skipped and the lock only constrains).
PIP_INSTALL := $(BIN)/pip install --no-cache-dir --disable-pip-version-check
NEED_GB := 8

$(STAMP): pyproject.toml plugins/lerobot_robot_marvin/pyproject.toml plugins/lerobot_policy_umibridge/pyproject.toml \
		requirements.lock
	@[ -n "$(PYTHON)" ] || { echo "umibridge needs Python >= 3.12 (LeRobot 0.7 does). Install one, e.g." \
		"'pyenv install 3.12' or your system's python3.12 package, or run make PYTHON=/path/to/python3.12"; exit 1; }
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 12))' || \
		{ echo "$(PYTHON) is $$($(PYTHON) -V 2>&1); umibridge needs Python >= 3.12"; exit 1; }
	@[ ! -x $(BIN)/python ] || $(BIN)/python -c 'import sys; sys.exit(sys.version_info < (3, 12))' || \
		{ echo "$(VENV) holds $$($(BIN)/python -V 2>&1), not >= 3.12: remove it (rm -rf $(VENV)) and run make again"; exit 1; }
	@free=$$(df -Pk . | awk 'NR==2 {print int($$4 / 1048576)}'); [ "$$free" -ge $(NEED_GB) ] || \
		echo "warning: $$free GB free here; installing .venv needs about $(NEED_GB) GB (CUDA torch wheels)" >&2
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP_INSTALL) --upgrade "pip>=24" >/dev/null
	@set -e; [ "$$(uname -sm)" = "Linux x86_64" ] || exit 0; \
	for req in $$(grep -E '^(nvidia-[a-z0-9-]+|triton|torch)==' requirements.lock); do \
		echo "pip install $$req"; $(PIP_INSTALL) --no-deps --quiet "$$req"; done
	$(PIP_INSTALL) -c requirements.lock -e ".[dev]"
	# LeRobot discovers third-party robots and policies by distribution name (lerobot_robot_*,
	# lerobot_policy_*): install the shims (--robot.type=marvin, --policy.type=umibridge_smolvla).
	$(PIP_INSTALL) --no-deps -e plugins/lerobot_robot_marvin
	$(PIP_INSTALL) --no-deps -e plugins/lerobot_policy_umibridge
	touch $(STAMP)

setup: $(STAMP)

# ---- the main job, stage by stage (each target is also runnable alone) ------------------
synth: $(STAMP)
	$(BIN)/umibridge synth --scale $(SCALE) --seed $(SEED) --out $(OUT)/raw --overwrite

datasets: $(STAMP)
	$(BIN)/umibridge convert all --src $(OUT)/raw --out $(OUT)/datasets --executor.workers $(WORKERS)

features: $(STAMP)
	$(BIN)/umibridge features --datasets $(OUT)/datasets --model tiny --out $(OUT)/features

# DINO self-supervised pretraining of a small Dinov2 on the datasets' frames (no labels; ~10 min on 2 cores);
# then `umibridge features --model $(OUT)/encoder` uses it (docs/features.md, "A DINO-pretrained encoder").
encoder: $(STAMP)
	$(BIN)/python -m umibridge.features.dino_pretrain --datasets $(OUT)/datasets --out $(OUT)/encoder \
		--seed $(SEED) --threads 1 --overwrite true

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

# Two pytest workers (pytest-xdist), a test file each: on the 2-core CI box the suite ran 12.5 min
# instead of ~16 serially (subprocess start-ups and ffmpeg leave a core idle). TEST_WORKERS=0: one process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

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
