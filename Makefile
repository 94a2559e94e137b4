# Two entry points of a fresh Debian machine: `make test` and `make evaluate`.
# Each creates .venv and installs the pinned packages it needs.
PYTHON ?= python3
# Where torch 2.13.0 comes from. Empty: pip's configured index (on the development machines a CPU
# build lies on disk; on plain PyPI, Linux x86_64, torch==2.13.0 is the CUDA build, several GB
# with its nvidia-* wheels). For a CPU-only install elsewhere:
#   make test TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
TORCH_INDEX_URL ?=
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test evaluate lint benchmark docs clean

$(STAMP): pyproject.toml scripts/setup_vulkan.sh
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned, so that no dependency resolves another (a newer CUDA) build.
	$(BIN)/pip install -q torch==2.13.0 $(if $(TORCH_INDEX_URL),--index-url $(TORCH_INDEX_URL))
	$(BIN)/pip install -q -e ".[dev,ray]"
	# ManiSkill renders through Vulkan: install CPU Vulkan (Mesa, bookworm-backports) if no device renders.
	bash scripts/setup_vulkan.sh $(BIN)/python
	touch $(STAMP)

test: $(STAMP)
	# two test processes (pytest-xdist), one file each at a time; tests/conftest.py orders the files
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder tests --doctest-modules uatorchrl

# The documentation site (docs/ and the docstrings, mkdocs-material + mkdocstrings) in strict
# mode: a broken link or reference fails the build. -> outputs/site/index.html
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

benchmark: $(STAMP)
	$(BIN)/python benchmarks/selector.py
	$(BIN)/python benchmarks/temperature.py
	$(BIN)/python benchmarks/env.py
	$(BIN)/python benchmarks/env_rebuild.py
	$(BIN)/python benchmarks/actor.py
	$(BIN)/python benchmarks/evaluate.py

# The main job: the evaluation recipe with the shipped checkpoint and its temperatures, on a small
# default (2 tasks x 5 held-out seeds x 3 strategies, 2 collector workers); prints the table.
EVAL_CONFIG ?= recipes/configs/evaluate_small.yaml
evaluate: $(STAMP)
	$(BIN)/python recipes/evaluate.py --config $(EVAL_CONFIG) $(EVAL_ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
