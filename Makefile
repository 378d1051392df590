# Two commands do all the setup: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run demo test test-fast test-process test-slow test-timing lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first: takes the CPU build already on disk, never a CUDA one.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[dev]"
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/hilobc serve --db sqlite:///data/hilobc.db

demo: $(STAMP)
	$(BIN)/hilobc demo

# Test tiers (markers in pyproject.toml). `make test` is what CI runs: the tiers in order,
# stopping at the first that fails; the timing tier runs last and alone. Each tier prints
# pytest's 30 slowest tests and its own wall time. pytest's exit code 5 (the tier selected no
# test) is not a failure.
FAST := not (process or server or slow or e2e or timing)
PROCESS := (process or server) and not (slow or e2e or timing)
SLOW := (slow or e2e) and not timing
define tier
	@echo "== tier $(1): -m \"$(2)\""
	@t0=$$(date +%s); $(BIN)/python -m pytest -q -m "$(2)" $(PYTEST_ARGS); rc=$$?; \
	  [ $$rc -eq 5 ] && rc=0; echo "== tier $(1): exit $$rc in $$(( $$(date +%s) - t0 )) s"; \
	  exit $$rc
endef

test: $(STAMP)
	$(MAKE) --no-print-directory test-fast
	$(MAKE) --no-print-directory test-process
	$(MAKE) --no-print-directory test-slow
	$(MAKE) --no-print-directory test-timing

test-fast: $(STAMP)
	$(call tier,fast,$(FAST))

test-process: $(STAMP)
	$(call tier,process,$(PROCESS))

test-slow: $(STAMP)
	$(call tier,slow,$(SLOW))

test-timing: $(STAMP)
	$(call tier,timing,timing)

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

bench: $(STAMP)
	$(BIN)/python bench/sim_speed.py

clean:
	rm -rf $(VENV) results
