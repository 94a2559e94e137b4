# Two entry points of a fresh Debian machine: `make test` and `make evaluate`.
# Each creates .venv and installs the pinned packages it needs.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test evaluate lint benchmark clean

$(STAMP): pyproject.toml scripts/setup_vulkan.sh
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# CPU torch first, so that no dependency resolves a multi-GB CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[dev]"
	# ManiSkill renders through Vulkan: install CPU Vulkan (Mesa, bookworm-backports) if no device renders.
	bash scripts/setup_vulkan.sh $(BIN)/python
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q tests --doctest-modules uatorchrl

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

benchmark: $(STAMP)
	$(BIN)/python benchmarks/selector.py
	$(BIN)/python benchmarks/temperature.py
	$(BIN)/python benchmarks/env.py
	$(BIN)/python benchmarks/actor.py

evaluate: $(STAMP)
	@echo "make evaluate: the evaluation recipe (recipes/evaluate.py) and the shipped checkpoint"
	@echo "have not landed yet (issues 4 and 5)."
	@echo "What exists now: the keyframe environment and demos (recipes/generate_demos.py), the"
	@echo "voxelizer, actor, TemperatureScaler, UncertaintyAwareSelector and decoder modules;"
	@echo "see README.md, docs/environment.md and docs/performance.md."
	@exit 2

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
