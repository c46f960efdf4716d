# Fresh-machine entry points (see README.md):
#   make demo   create .venv on first use, install, train the embedded demo scene on the CPU
#   make test   create .venv on first use, install, run the test suite
#   make test-fast  the same without the tests marked slow
#   make wheel-test  build the wheel, install it into a fresh venv, run the demo from an empty directory
# CPU machines pin torch==2.13.0 (CPU build). For CUDA, install a CUDA torch build into the venv
# first (make TORCH="torch==2.13.0 --index-url <your CUDA wheel index>" install), or see README.md.

PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch==2.13.0
# the optional features the tests exercise (wandb's test skips without it)
EXTRAS ?= dev,colmap,video,tensorboard
DEVICE ?= cpu
ARGS ?=
PYTEST_ARGS ?=

BIN := $(VENV)/bin
STAMP := $(VENV)/.adele-installed

.PHONY: install demo test test-fast wheel-test clean-venv

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install $(TORCH)
	$(BIN)/python -m pip install -e ".[$(EXTRAS)]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/adele-train --config configs/demo.yaml --device $(DEVICE) --out runs/demo --force $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" $(PYTEST_ARGS)

wheel-test: $(STAMP)
	.ci/wheel_test.sh $(BIN)/python "$(TORCH)"

clean-venv:
	rm -rf $(VENV)
