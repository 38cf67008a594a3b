# Every user-facing target builds (or refreshes) the local virtual environment first.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
ARGS   ?=
export MUJOCO_GL ?= egl
export JAX_COMPILATION_CACHE_DIR ?= $(CURDIR)/.jax_cache

.PHONY: test test-slow train bench bench-quick lint experiments clean

# The package index sometimes resets connections (seen in CI); an install is retried twice.
define pip_install
	@for i in 1 2 3; do $(PY) -m pip install -q $(1) && exit 0; \
	  [ $$i -lt 3 ] && echo "pip install failed (try $$i of 3); retrying in $$((30 * i)) s" >&2 \
	  && sleep $$((30 * i)); done; echo "error: pip install failed 3 times" >&2; exit 1
endef

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (dexjax needs Python >= 3.11; set PYTHON=...)"; exit 1; }
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(call pip_install,--upgrade pip setuptools wheel)
	$(call pip_install,-e ".[dev]")
	@touch $(STAMP)

# `make bench` also installs the optional peers (Brax trainers, Playground's FingerTurnEasy).
PEERS := $(VENV)/.peers
$(PEERS): $(STAMP)
	$(call pip_install,-e ".[dev,peers]")
	@touch $(PEERS)

test: $(STAMP)
	$(PY) -m pytest -q -x -n 2 --dist loadfile --no-loadscope-reorder --timeout=900 --durations=15 $(PYTEST_ARGS)

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow --timeout=3600 $(PYTEST_ARGS)

train: $(STAMP)
	$(PY) -m dexjax.train $(ARGS)

bench: $(PEERS)
	$(PY) -m bench $(ARGS)

bench-quick: $(PEERS)
	$(PY) -m bench --quick $(ARGS)

experiments: $(STAMP)
	$(PY) -m experiments $(ARGS)

lint: $(STAMP)
	$(PY) -m ruff check dexjax tests bench experiments

clean:
	rm -rf $(VENV) .jax_cache .pytest_cache build *.egg-info runs bench/results/tmp
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
