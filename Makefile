# One runner for everything. `make demo` sets up and runs the main job; `make test` sets up and runs
# every test. Set-up is stamp-driven: a second run with nothing changed takes about a second.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMPS := .build-stamps
RUST_SOURCES := $(shell find rust -name '*.rs') Cargo.toml Cargo.lock
PY_SOURCES := $(wildcard mitsuba_plugin/*.py mitsuba_plugin/*/*.py)
EXT    := $(STAMPS)/extension
MAPS_DIR := scenes/maps
# The stamp lives beside the maps, so that deleting the folder regenerates them.
MAPS   := $(MAPS_DIR)/.stamp

.PHONY: all setup demo report test test-rust test-python stability clean
all: demo

setup: $(STAMPS)/libllvm $(EXT) $(MAPS)

# Dr.Jit's LLVM variants need a shared libLLVM >= 16; Debian's libllvm19 is the one known to work.
$(STAMPS)/libllvm:
	@mkdir -p $(STAMPS)
	@if ls /usr/lib/*/libLLVM-19*.so* /usr/lib/*/libLLVM.so.19* >/dev/null 2>&1; then \
	  echo "libLLVM 19 present"; \
	else \
	  echo "installing Debian's libllvm19 (Dr.Jit's LLVM variants need it)"; \
	  SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libllvm19; \
	fi
	@touch $@

$(STAMPS)/venv:
	@mkdir -p $(STAMPS)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "maturin>=1.7,<2"
	@touch $@

# Release build of the extension into mitsuba_plugin/, with the package's dependencies (and the test
# extras) installed from pyproject.toml by maturin.
$(EXT): $(STAMPS)/venv $(RUST_SOURCES) pyproject.toml
	VIRTUAL_ENV=$(abspath $(VENV)) $(VENV)/bin/maturin develop --release --extras test -q
	@touch $@

Cargo.lock:
	cargo generate-lockfile

# The environment maps the shipped scenes use (generated, deterministic); rewritten when maps.py changes.
$(MAPS): mitsuba_plugin/tools/maps.py | $(EXT)
	$(PY) -m mitsuba_plugin maps --out $(MAPS_DIR)
	@touch $@

report: setup
	$(PY) -m mitsuba_plugin report --out out/report

demo: setup
	$(PY) -m mitsuba_plugin demo --out out

test: test-rust test-python

test-rust: setup
	cargo test --release -q

test-python: setup
	$(PY) -m pytest -q tests

# The stability campaign's full versions: writes docs/STABILITY.md (a few minutes on 2 cores).
stability: setup
	$(PY) scripts/stability.py --out docs/STABILITY.md

# Benchmarks of issue 6 (a few minutes on 2 cores): ours, the baseline and the ratio, medians over
# repeated runs; writes docs/BENCH.md. `make bench-quick` only checks that they run.
bench: setup
	$(PY) benchmarks/bench.py --out docs/BENCH.md

bench-quick: setup
	$(PY) benchmarks/bench.py --quick

clean:
	rm -rf $(STAMPS) target out $(MAPS_DIR) mitsuba_plugin/_core*.so
