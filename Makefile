# Two entry points (README Quick start): `make reproduce` and `make test`.
# Each creates .venv when missing and installs the package with its dependencies.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: reproduce test lint venv clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# CPU PyTorch first, pinned, so nothing else can pull a CUDA build.
	$(PY) -m pip install --quiet torch==2.13.0
	# The sumo extra (libsumo, ~314 MB) runs the SUMO tests and reproduce's "Under SUMO drivers".
	$(PY) -m pip install --quiet -e '.[test,sumo]'
	# Compile and cache the numba kernels now, so the first reproduce (whose jobs start side by side,
	# each compiling on a cold cache) runs as fast as a second one (benchmarks/first_run.py).
	$(PY) -m safeplatoon.commands.warmup
	touch $(STAMP)

venv: $(STAMP)

reproduce: $(STAMP)
	$(VENV)/bin/safeplatoon reproduce --out results

# One pytest-xdist worker per core; tests sharing a module's fixture run on one worker (loadgroup,
# tests/conftest.py).
test: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks experiments
	$(PY) -m pytest -q -n auto --dist loadgroup

clean:
	rm -rf $(VENV) results
