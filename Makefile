# nnsynth — set-up, demo and tests. Each target creates .venv when it is missing.
#   make demo   set up, then run the main job on the shipped robot benchmark and verify its certificate
#   make test   set up, then run the test suite
#   make lint   set up, then ruff and the type checker (mypy; strict on the core modules)

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# The CPU build of torch is installed first so that the range in pyproject.toml (torch>=2.2) is
# already satisfied and pip does not pull a multi-GB CUDA build. Override TORCH to choose another.
TORCH ?= torch==2.13.0
# The extras installed with nnsynth: the test tools and Ray (--workers). `make test VENV=.venv-bare
# EXTRAS=dev` runs the suite without any optional extra, as .ci/run does once.
EXTRAS ?= dev,ray
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check "$(TORCH)"
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e ".[$(EXTRAS)]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/nnsynth-check parse models/robot2d/reach-avoid.ltl --model models/robot2d/robot2d.nnm
	$(BIN)/nnsynth-check models/robot2d/robot2d.nnm models/robot2d/reach-avoid.ltl
	$(BIN)/nnsynth-check verify nnsynth-out/robot2d-reach-avoid/certificate.json

# two pytest-xdist workers, one file each at a time (module fixtures built once); PYTEST_ARGS adds
# options, e.g. `make test PYTEST_ARGS="-n 0"` for one process
PYTEST_ARGS ?=
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check nnsynth_spec tests benchmarks
	$(BIN)/mypy

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis
