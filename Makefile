# gplab: `make demo` runs the main job on the embedded default; `make test` runs the whole suite.
# Both create .venv on a fresh machine; torch==2.13.0 (CPU) is installed first so nothing pulls a CUDA build.

SHELL   := /bin/bash
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
DEVSTAMP:= $(VENV)/.installed-dev
TORCH   := torch==2.13.0
LOCK    := requirements.lock
DEVLOCK := requirements-dev.lock
LOCKENV := .lock-venv

.PHONY: demo test lint unit integration bench clean lock screenshots

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

# The pinned versions of requirements.lock (and requirements-dev.lock for the test tools), then gplab itself
# without resolving anything again; `make lock` re-resolves the pins from pyproject.toml's ranges.
$(STAMP): $(BIN)/python pyproject.toml $(LOCK)
	$(BIN)/pip install -q $(TORCH)
	$(BIN)/pip install -q -r $(LOCK)
	$(BIN)/pip install -q --no-deps -e .
	touch $@

$(DEVSTAMP): $(STAMP) $(DEVLOCK)
	$(BIN)/pip install -q -r $(DEVLOCK)
	touch $@

# Re-resolve the lock files in a scratch venv: the newest releases pyproject.toml's ranges admit (torch stays
# 2.13.0, the CPU wheel). Review the diff, run `make test`, commit both files.
lock:
	rm -rf $(LOCKENV)
	$(PY) -m venv $(LOCKENV)
	$(LOCKENV)/bin/python -m pip install -q --upgrade pip
	$(LOCKENV)/bin/pip install -q $(TORCH)
	$(LOCKENV)/bin/pip install -q .
	{ echo "# gplab's runtime pins, written by 'make lock' from pyproject.toml's ranges; do not edit by hand."; \
	  $(LOCKENV)/bin/pip freeze --exclude-editable | grep -v '^gplab[= @]' | sed 's/^torch==.*/torch==2.13.0/' \
	  | LC_ALL=C sort; } > $(LOCK)
	$(LOCKENV)/bin/pip install -q '.[dev]'
	{ echo "# gplab's test and lint tools, written by 'make lock'; do not edit by hand."; echo "-r $(LOCK)"; \
	  $(LOCKENV)/bin/pip freeze --exclude-editable | grep -v '^gplab[= @]' | sed 's/^torch==.*/torch==2.13.0/' \
	  | LC_ALL=C sort | LC_ALL=C comm -13 <(grep -v '^#' $(LOCK)) -; } > $(DEVLOCK)
	rm -rf $(LOCKENV)

demo: $(STAMP)
	$(BIN)/gplab demo --data-dir data/demo

lint: $(DEVSTAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy schemas orchestrator robots workers
	$(BIN)/lint-imports

test: lint
	$(BIN)/python -m pytest -q

unit: $(DEVSTAMP)
	$(BIN)/python -m pytest -q -m "not integration"

bench: $(STAMP)
	$(BIN)/python benchmarks/dispatch.py

# The README's viewer screenshots: a PILCO, a BO and a GP-MPC demo (skipped when their data dirs hold an experiment),
# opened in the Rerun web viewer in headless Chromium (installed from Debian when missing; needs root).
SHOTS_PILCO := data/shots-pilco
SHOTS_BO    := data/shots-bo
SHOTS_MPC   := data/shots-gpmpc
screenshots: $(STAMP)
	@test -n "$$(ls $(SHOTS_PILCO)/experiments 2>/dev/null)" || $(BIN)/gplab demo --data-dir $(SHOTS_PILCO)
	@test -n "$$(ls $(SHOTS_BO)/experiments 2>/dev/null)" || \
	  $(BIN)/gplab demo --data-dir $(SHOTS_BO) --spec examples/cartpole-bo-balance.yaml
	$(BIN)/python benchmarks/viewer_screenshots.py --install --data-dir $(SHOTS_PILCO) --out docs/screenshots
	$(BIN)/python benchmarks/viewer_screenshots.py --install --data-dir $(SHOTS_BO) --out docs/screenshots
	@test -n "$$(ls $(SHOTS_MPC)/experiments 2>/dev/null)" || \
	  $(BIN)/gplab demo --data-dir $(SHOTS_MPC) --spec examples/cartpole-gpmpc-safe.yaml
	$(BIN)/python benchmarks/viewer_screenshots.py --install --data-dir $(SHOTS_MPC) --out docs/screenshots

clean:
	rm -rf $(VENV) data .pytest_cache .mypy_cache .ruff_cache
