# counterdrone: `make demo` runs the main job, `make test` the checks and tests.
# Each target creates .venv and installs what it needs by itself.

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
DEMO_OUT ?= out/demo

.PHONY: demo validate test lint typecheck mutation-check clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first, pinned, so that the project's range adds nothing (a CPU build is on disk).
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev]'
	# open3d needs libusb-1.0 from the system; the pilot station's tests a chromium.
	$(BIN)/python -c 'import open3d' 2>/dev/null && command -v chromium >/dev/null \
		|| ./.ci/install-system-libs
	$(BIN)/python -c 'import open3d, jsbsim, pymavlink, torch, gymnasium, cv2, filterpy, aiohttp, av, playwright'
	touch $(STAMP)

DEMO_AGENT ?= $(shell test -f agents/pretrained/ch6-model1.pt && echo pretrained:ch6-model1 || echo direct)

# The main job: the real-time bridge plus an agent over MAVLink/UDP, 10 episodes.
demo: $(STAMP)
	$(BIN)/counterdrone demo --scenario thesis/ch6-model1 --episodes 10 --agent $(DEMO_AGENT) \
		--out $(DEMO_OUT)

# The flight-core validation table and plots.
validate: $(STAMP)
	$(BIN)/counterdrone validate-flight --plot $(DEMO_OUT)/validate-flight \
		--json-out $(DEMO_OUT)/validate-flight.json

lint: $(STAMP)
	$(BIN)/ruff check sim_bridge autopilot_emulator agents detection scenarios tests

typecheck: $(STAMP)
	$(BIN)/mypy

test: lint typecheck
	$(BIN)/pytest -q

# Drift between the compiled OFFBOARD tick and the commander: each mutation of one rule on
# one side must fail a test (a few minutes; not part of `make test`).
mutation-check: $(STAMP)
	$(BIN)/python tests/mutation_check.py

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache *.egg-info
