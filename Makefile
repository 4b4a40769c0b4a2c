# torchtrack: the two front-door commands are `make demo` and `make test`.
PYTHON ?= python3
# A plain `torch` requirement pulls a CUDA build of several GB; install this first when torch is missing.
TORCH_SPEC ?= torch==2.13.0
PIP := $(PYTHON) -m pip
DEMO_OUT ?= out/demo
# Extras installed by `setup`; CI adds the optional ones (`EXTRAS=dev,test-extras`).
EXTRAS ?= dev

.PHONY: setup demo test test-slow bench

setup:
	@$(PYTHON) -c "import torch" 2>/dev/null || $(PIP) install "$(TORCH_SPEC)"
	$(PIP) install -q -e ".[$(EXTRAS)]"

demo: setup
	$(PYTHON) -m torchtrack demo --out $(DEMO_OUT)

test: setup
	$(PYTHON) -m pytest

test-slow: setup
	$(PYTHON) -m pytest -m slow

bench: setup
	for s in scripts/bench_*.py; do $(PYTHON) $$s || exit 1; done
