# Developer loop. `make demo` and `make test` create .venv (Python 3.12) and install on first use.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
EMMA_SHARED ?= $(abspath ../shared)
export EMMA_SHARED
export HF_HUB_OFFLINE := 1
# ManiSkill's Bridge assets: the folder that contains data/robots/widowx.
MS_ASSET_DIR ?= $(EMMA_SHARED)/data/maniskill_bridge_assets
# Simulator variables (software Vulkan, assets, LIBERO config) written by `make sim-setup`.
-include .sim/env.mk

# python3.12 on PATH if it works, else pyenv's 3.12 (the pyenv shim fails unless 3.12 is selected).
PYTHON312 := $(shell for p in python3.12 $$(pyenv root 2>/dev/null)/versions/3.12*/bin/python3.12 \
	$$HOME/.pyenv/versions/3.12*/bin/python3.12 /usr/bin/python3.12; do \
	"$$p" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null && { echo "$$p"; break; }; done)

.PHONY: install install-test-extras sim-setup record-expert sim-study demo test test-long lint format bench bench-sim bench-train clean

$(VENV)/.installed: pyproject.toml
	@test -n "$(PYTHON312)" || { echo "Python 3.12 not found: install it (e.g. 'pyenv install 3.12') or put python3.12 on PATH"; exit 1; }
	@test -x $(PY) || $(PYTHON312) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	$(PY) -m lerobot_emma.setup.system_packages torchcodec
	@touch $@

install: $(VENV)/.installed

# The optional extras that tests cover (their tests skip, saying why, without them); CI installs them.
TEST_EXTRAS := gemini,viz,scale
install-test-extras: install
	$(PY) -m pip install --quiet -e ".[dev,$(TEST_EXTRAS)]"

# ManiSkill3 (SimplerEnv-Bridge tasks) + a software Vulkan + LIBERO; idempotent, never prompts.
sim-setup: install
	$(VENV)/bin/emma-sim-setup --sim-dir=.sim --asset-dir=$(MS_ASSET_DIR)

# 20 scripted-expert demos per Bridge task, through the converter's stages, into our dataset format.
record-expert: install
	$(VENV)/bin/emma-record-expert --episodes_per_task=20 --dataset.root=outputs/datasets/sim_expert \
		--dataset.overwrite=true

# The closed-loop study: expert demos -> lerobot-train (emma_x, openvla) -> lerobot-eval; docs/benchmarks.md.
# SIM_STUDY_FLAGS adds flags, e.g. SIM_STUDY_FLAGS="--seeds 1000,2000,3000 --ablations" (emma-sim-study --help);
# each (variant, seed) writes its result cell under docs/results/ (commit them).
sim-study: install
	$(VENV)/bin/emma-sim-study --record $(SIM_STUDY_FLAGS)

demo: install
	$(VENV)/bin/emma-build-dataset --data_dir=$(EMMA_SHARED)/data/bridge_rlds_sample/1.0.0 \
		--root=outputs/datasets/bridge_sample_emma --repo_id=local/bridge_sample_emma --overwrite=true \
		--annotator.backend=heuristic --gripper_locator.method=ecot
	$(VENV)/bin/emma-viz episode --dataset=outputs/datasets/bridge_sample_emma --episode=5 \
		--out=outputs/viz/bridge_sample_episode5.mp4
	$(VENV)/bin/emma-viz segments --dataset=outputs/datasets/bridge_sample_emma --episode=5 \
		--out=outputs/viz/bridge_sample_episode5_segments.png

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: install
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

# The suite on TEST_WORKERS processes (pytest-xdist), one torch thread each so that they do not fight over
# the cores; the `long` end-to-end tests (the installed wheel's sim setup and study, the sharded builds
# killed mid-task and run as Slurm arrays) are `make test-long`'s.
TEST_WORKERS ?= 2
test: lint
	OMP_NUM_THREADS=1 $(VENV)/bin/pytest -q -n $(TEST_WORKERS) --dist worksteal -m "not long"

test-long: install
	$(VENV)/bin/pytest -q -m long

bench: install
	$(PY) scripts/bench_labels.py
	$(PY) scripts/bench_build.py
	$(PY) scripts/bench_backbone.py
	$(PY) scripts/bench_policy.py

bench-sim: install
	$(PY) scripts/bench_expert.py

# The training step with the LM head's loss three ways (logits everywhere, at the supervised rows, the
# chunked loss training uses), the last also with freed memory kept (the default), and with gradient
# checkpointing off/on, on the sim study's demos.
bench-train: install
	$(PY) scripts/bench_train.py
	$(PY) scripts/bench_checkpointing.py

clean:
	rm -rf $(VENV) .sim outputs .pytest_cache .ruff_cache
