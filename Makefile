# One entry point for set-up, build, tests and the main job.
#   make setup   venv + pinned wheels + CMake fix-up + colcon build (idempotent)
#   make test    everything the CI runs (lint, unit, ROS, firmware tests)
#   make demo    the main job: drinking task on the simulated exoskeleton, recorded
# With /opt/ros/jazzy present, the system ROS is used and only the other dependencies
# are installed into the venv (created with --system-site-packages).

SHELL := /bin/bash
.SHELLFLAGS := -e -o pipefail -c
ROOT := $(CURDIR)
VENV := $(ROOT)/.venv
PY := $(VENV)/bin/python
SYSTEM_ROS := $(wildcard /opt/ros/jazzy/setup.bash)
ENV := source $(ROOT)/tools/env.sh
PKG_SOURCES := $(shell find src -type f \( -name '*.py' -o -name '*.msg' -o -name '*.srv' -o -name '*.action' -o -name '*.xml' -o -name '*.txt' -o -name '*.yaml' -o -name '*.cfg' -o -name '*.json' -o -name '*.md' \) -not -path '*/__pycache__/*' 2>/dev/null)
# The firmware core is compiled into exo_hw_bridge (its emulated device runs it).
FIRMWARE_SOURCES := $(wildcard firmware/core/*.[ch] firmware/host/*.[ch])

.PHONY: setup build test lint format demo freeze clean firmware-tools browser bench

setup: $(VENV)/.deps-installed install/.built .cache/numba/.warm firmware-tools browser

$(VENV)/bin/python:
ifeq ($(SYSTEM_ROS),)
	python3.11 -m venv $(VENV)
else
	python3 -m venv --system-site-packages $(VENV)
endif

$(VENV)/.deps-installed: $(VENV)/bin/python requirements/base.txt requirements/ros-wheels.txt requirements/constraints.txt tools/fix_ros_wheels_cmake.py
ifeq ($(SYSTEM_ROS),)
	$(PY) -m pip install --quiet -r requirements/ros-wheels.txt -r requirements/base.txt -c requirements/constraints.txt
	$(PY) tools/fix_ros_wheels_cmake.py $(VENV)
else
	$(PY) -m pip install --quiet -r requirements/base.txt -c requirements/constraints.txt
endif
	touch $@

# colcon is incremental, but even a no-op build costs seconds: rebuild only when a package
# file changed. `python -m colcon`: the console scripts get the venv's python, which has the
# pip packages, also where the system's /usr/bin/colcon comes first (a full ROS install).
install/.built: $(VENV)/.deps-installed $(PKG_SOURCES) $(FIRMWARE_SOURCES)
	$(ENV) && python -m colcon build --base-paths src --event-handlers console_cohesion- summary- $(COLCON_ARGS)
	touch $@

build: install/.built

# The compiled kernels (exo_planning.compiled) of the installed and of the checked-out
# sources, cached on disk, so that no node compiles on its first control cycle.
.cache/numba/.warm: install/.built $(PKG_SOURCES) tools/warm_kernels.py
	$(ENV) && python tools/warm_kernels.py --source-tree
	mkdir -p $(@D) && touch $@

# Debian's cross compiler for the Arduino Due firmware (Cortex-M3), when not present.
firmware-tools:
	@command -v arm-none-eabi-gcc >/dev/null || { \
	  echo "installing gcc-arm-none-eabi (Debian) for the firmware cross-build"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq gcc-arm-none-eabi libnewlib-arm-none-eabi >/dev/null; }

# Debian's chromium for the operator console's browser tests (driven by the playwright
# package with executable_path=/usr/bin/chromium; `playwright install` is never run).
browser:
	@command -v chromium >/dev/null || { \
	  echo "installing chromium (Debian) for the browser tests"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; }

lint: $(VENV)/.deps-installed
	$(VENV)/bin/ruff check src test tools bench
	$(VENV)/bin/ruff format --check src test tools bench

format: $(VENV)/.deps-installed
	$(VENV)/bin/ruff format src test tools bench
	$(VENV)/bin/ruff check --fix src test tools bench

test: setup
	$(ENV) && tools/run_tests.sh

# The main job (full length, 68 s of sim time); each run replaces runs/drinking.
demo: setup
	rm -rf runs/drinking
	$(ENV) && exo run drinking --controller fsmc --gravity partial --seed 0 --out runs/drinking

freeze:
	$(PY) -m pip freeze --exclude-editable | sed '/ @ file/d' > requirements/constraints.txt.new
	{ echo "# Exact versions of every Python package installed into .venv (pip freeze of a working set-up)."; \
	  echo "# Update with: make freeze"; cat requirements/constraints.txt.new; } > requirements/constraints.txt
	rm requirements/constraints.txt.new


# Benchmarks (not part of `make test`): docs/benchmarks.md.
bench: setup
	$(ENV) && python bench/run_all.py

clean:
	rm -rf build install log
