# Every target builds the environment from environment.lock first (once; re-run only when the lock changes).
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-from-lock
PRESET ?= quick

.PHONY: env test reproduce bench lock kernel clean-env

env: $(STAMP)

$(STAMP): environment.lock
	@echo ">>> creating $(VENV) from environment.lock (first time only; a few minutes)"
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	set -o pipefail; $(PY) -m pip install --quiet --disable-pip-version-check --require-hashes --no-deps -r environment.lock 2>&1 \
	  | { grep -v "is ignored: it is neither a file nor a directory" || true; }
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	$(PY) -m ipykernel install --sys-prefix --name kshot-paper --display-name "Python (kshot-paper)" >/dev/null
	@touch $(STAMP)
	@echo ">>> environment ready: $(VENV)"

## The README's test command.
test: $(STAMP)
	$(PY) -m pytest

## The README's main command: regenerate the paper's figures (PRESET=smoke|quick|paper).
reproduce: $(STAMP)
	$(PY) -m kshot_paper.reproduce --preset $(PRESET)

bench: $(STAMP)
	$(PY) -m kshot_paper.bench

## Regenerate environment.lock from requirements.in (needs network to PyPI).
lock:
	@test -x .venv-lock/bin/uv || ($(PYTHON) -m venv .venv-lock && .venv-lock/bin/pip install --quiet uv==0.13.8)
	.venv-lock/bin/uv pip compile requirements.in --generate-hashes --python-version 3.11 \
	  --python-platform x86_64-manylinux_2_28 --find-links /opt/wheels --emit-find-links \
	  --no-header -o environment.lock
	@! grep -q '^nvidia-' environment.lock || (echo "environment.lock pulls CUDA packages: refusing" && exit 1)

clean-env:
	rm -rf $(VENV)
