# g1reach: two commands do all set-up on a fresh machine.
#   make serve   installs if needed, starts the service on the embedded default
#   make test    installs if needed, runs the whole test suite
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install test bench serve clean wheel-smoke docs

$(STAMP): pyproject.toml requirements.lock
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first, pinned: takes the local CPU wheel instead of a CUDA build
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -r requirements.lock
	$(PY) -m pip install -q --no-deps -e .
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

# the wheel in a fresh venv without torch/SB3, from an empty directory (CI runs it after test)
wheel-smoke:
	PYTHON=$(PYTHON) bash scripts/wheel_smoke.sh

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

serve: $(STAMP)
	$(VENV)/bin/g1reach serve

# the docs site into ./site (strict: a broken link fails; make test builds it too)
docs: $(STAMP)
	$(VENV)/bin/mkdocs build

clean:
	rm -rf $(VENV) build dist site *.egg-info
