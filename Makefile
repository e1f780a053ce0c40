# The README's commands. Each target builds .venv and installs the project first.
#
# PYTHON: the first of $(PYTHON_CANDIDATES) on PATH that runs and is Python >= 3.11 (a pyenv shim
# for a version that is not installed runs and fails, so each candidate is asked for its version);
# `make PYTHON=/path/to/python3.x` picks one by hand (it is checked the same way).
PYTHON_CANDIDATES := python3.13 python3.12 python3.11 python3
PY_OK  = $(1) -c 'import sys; sys.exit(sys.version_info < (3, 11))' >/dev/null 2>&1
PYTHON ?= $(firstword $(foreach p,$(PYTHON_CANDIDATES),$(shell $(call PY_OK,$(p)) && echo $(p))))
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
WARM   := $(VENV)/.compiled
KERNELS := autopilot/vehicle/terms.py autopilot/vehicle/kernels.py autopilot/estimation/kernels.py \
	autopilot/estimation/state_layout.py autopilot/control/kernels.py obfn_protocol/funnel.py \
	thruster_bus/health_kernel.py sil_plant/fleet/compiled.py sil_plant/fleet/health_compiled.py

# Test tiers (tests/conftest.py marks the tests; pyproject.toml declares the markers):
#   test-fast  unit tests on simulated clocks: no SIL subprocess, no real-time wait, no long flight.
#   test       the whole suite: the parallel part on two xdist workers (--dist loadgroup: the
#              tests sharing a module-scoped fixture on one worker, the rest one by one), then the
#              tests that need a quiet CPU (marker `realtime`) one at a time with nothing beside.
PYTEST       := $(PY) -m pytest
XDIST        ?= -n 2 --dist loadgroup
DURATIONS    ?= --durations=25

# The test targets write byte code even where the environment says not to (PYTHONDONTWRITEBYTECODE=1,
# as on this project's CI hosts; an empty value is "unset" to Python): without it every xdist worker
# re-runs pytest's assertion rewrite of every test module (about 7 s of CPU a worker) and every SIL
# process compiles the project's modules again (the MAVLink dialect alone 0.56 s), at every start.
test test-fast: export PYTHONDONTWRITEBYTECODE :=

.PHONY: demo paper test test-fast lint bench clean

$(STAMP): pyproject.toml
	@test -n "$(PYTHON)" || { echo "make: no Python >= 3.11 found (tried $(PYTHON_CANDIDATES)); install one or run make PYTHON=/path/to/python3.11+" >&2; exit 1; }
	@$(call PY_OK,$(PYTHON)) || { echo "make: PYTHON=$(PYTHON) is not a working Python >= 3.11" >&2; exit 1; }
	@echo "make: using $(PYTHON) ($$($(PYTHON) -c 'import sys; print(sys.version.split()[0])'))"
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# numba's kernels compiled once per machine and cached beside their sources, all again when one
# changes: numba checks a cached function against its own file only, so a kernel that inlines one
# from another file (the fleet's plant inlines eq. (1)) would keep running the old code; the caches
# of every kernel file are removed first.
$(WARM): $(STAMP) $(KERNELS)
	rm -f $(foreach k,$(KERNELS),$(dir $(k))__pycache__/$(basename $(notdir $(k))).*.nb[ic])
	$(PY) -c 'from autopilot.vehicle import kernels; kernels.warm()'  # eq. (1)
	$(PY) -c 'from autopilot.estimation import kernels; kernels.warm()'  # the navigation filter's tick
	$(PY) -c 'from autopilot.control import kernels; kernels.warm()'  # the funnel
	$(PY) -c 'from thruster_bus import health_kernel; health_kernel.warm()'  # the ESC health monitor
	$(PY) -c 'from sil_plant.fleet import compiled; compiled.warm()'  # the fleet's batched plant
	$(PY) -c 'from sil_plant.fleet import health_compiled; health_compiled.warm()'  # the fleet's ESC Status round
	touch $(WARM)

demo: $(WARM)
	$(VENV)/bin/obfn-sil demo --out out/demo

paper: $(WARM)
	$(VENV)/bin/obfn-sil paper --case all --out out/paper

test: $(WARM)
	$(PYTEST) -q $(XDIST) $(DURATIONS) -m "not realtime"
	$(PYTEST) -q $(DURATIONS) -m realtime

test-fast: $(WARM)
	$(PYTEST) -q $(XDIST) $(DURATIONS) -m "not slow and not sil and not realtime"

# Lint: ruff (lint and format), the import contracts ([tool.importlinter]) and mypy on the
# vehicle's core, the scenario file and runner and the fleet ([tool.mypy]). Every step runs; the
# target fails if any failed.
lint: $(STAMP)
	@rc=0; \
	$(VENV)/bin/ruff check . || rc=1; \
	$(VENV)/bin/ruff format --check . || rc=1; \
	$(VENV)/bin/lint-imports || rc=1; \
	$(VENV)/bin/mypy || rc=1; \
	exit $$rc

bench: $(WARM)
	$(PY) -m bench.run

clean:
	rm -rf $(VENV) out .pytest_cache

# --- SocketCAN vcan (vcan/README.md) ------------------------------------------------------------
# `make test-vcan` runs tests/vcan over a real vcan0: the host's if its kernel has CAN, else inside
# a small qemu VM (Debian's stock kernel, cached under $(VCAN_CACHE); packages from Debian).
# VCAN_CMD='...' runs that command instead (e.g. VCAN_CMD=false must fail); VCAN_ARGS passes
# more flags to vcan/run.py (e.g. VCAN_ARGS='--mode vm').
VCAN_CACHE   := .cache/vcan
VCAN_TIMEOUT ?= 1200
VCAN_CMD     ?=
VCAN_ARGS    ?=

.PHONY: test-vcan vcan-cache

test-vcan: export VCAN_CMD := $(VCAN_CMD)
test-vcan: $(WARM)
	$(PY) -m vcan.run --cache $(VCAN_CACHE) --timeout $(VCAN_TIMEOUT) $(VCAN_ARGS) $(if $(VCAN_CMD),--cmd "$$VCAN_CMD")

vcan-cache: $(STAMP)
	$(PY) -m vcan.image --cache $(VCAN_CACHE)
