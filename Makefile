# Two commands for a newcomer: `make demo` and `make test` (both set up .venv first).

# Network hygiene: every process started from here discovers ROS peers on localhost only,
# in a domain of its own: derived from the process id (1..100) unless given, e.g.
# `make test ROS_DOMAIN_ID=42`.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
ifeq ($(origin ROS_DOMAIN_ID),undefined)
ROS_DOMAIN_ID := $(shell echo $$(( $$$$ % 100 + 1 )))
endif
export ROS_DOMAIN_ID

PYTHON ?= python3.11
VENV := .venv
STAMP := $(VENV)/.stamp
PYTEST_ARGS ?=

.PHONY: setup test lint demo reliability clean

setup: $(STAMP)

# Re-installs only when a file that defines the environment changed.
$(STAMP): requirements.txt setup.py setup.cfg package.xml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet -r requirements.txt
	$(VENV)/bin/python -m pip install --quiet --no-deps -e .
	touch $(STAMP)

test: setup
	$(VENV)/bin/python -m pytest $(PYTEST_ARGS)

# The fault, hostile-input and recovery tests (doc/reliability.md), their figures in one table.
reliability: setup
	$(VENV)/bin/python -m pytest test -m reliability --reliability-json doc/data/reliability.json $(PYTEST_ARGS)
	$(VENV)/bin/python doc/generate.py

lint: setup
	$(VENV)/bin/python -m pytest -m linter $(PYTEST_ARGS)

# The paper's experiment through emulator, CAN (python-can virtual), can_bridge, controller
# and ilc in one process, lockstep at 2 kHz, beside the offline run at the same rate and seed.
demo: setup
	$(VENV)/bin/experiment --output results/ros
	@echo "demo: results in results/ros/ (report.md, results.json, fig*.png, run.mcap)"

clean:
	rm -rf $(VENV) build install log .pytest_cache *.egg-info
