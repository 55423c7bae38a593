# CASE on ROS 2. The README's two commands are `make test` and `make demo`; both first run
# `make setup`, an idempotent setup (venv, pinned requirements, colcon build of ros_ws).
# See docs/setup.md.
SHELL := /bin/bash
.SHELLFLAGS := -eo pipefail -c

VENV := .venv
# Run a command in the venv with the ROS 2 environment sourced.
ROS_ENV := source scripts/ros_env.sh &&

.PHONY: all setup test lint pytest demo sim-demo lock clean distclean

all: test

setup:
	@bash scripts/setup_env.sh

# -n: pytest-xdist workers (one per core of the 2-core CI machine; `make test PYTEST_WORKERS=0`
# runs the suite in one process). --durations: the slowest tests in every run's log, to keep
# the suite under 15 minutes.
PYTEST_WORKERS ?= 2
PYTEST := python -m pytest -q -n $(PYTEST_WORKERS) --durations=20 tests

test: setup
	$(ROS_ENV) ruff check .
	$(ROS_ENV) $(PYTEST)

lint: setup
	$(ROS_ENV) ruff check .

pytest: setup
	$(ROS_ENV) $(PYTEST)

# The main job: the whole ROS 2 system (scripts/main_job.py).
demo: setup
	$(ROS_ENV) python scripts/main_job.py

# The simulator alone, the expert acting (scripts/demo.py).
sim-demo: setup
	$(ROS_ENV) python scripts/demo.py

# Regenerate requirements-lock.txt (every distribution in the venv, pinned) after changing
# requirements.txt: make lock && make setup
lock:
	@test -x $(VENV)/bin/python || bash scripts/setup_env.sh
	$(VENV)/bin/python -m pip install --disable-pip-version-check -q -r requirements.txt
	$(VENV)/bin/python scripts/setup/freeze_lock.py > requirements-lock.txt.tmp
	mv requirements-lock.txt.tmp requirements-lock.txt  # a failed freeze keeps the lock

# Remove the colcon build; `distclean` also removes the venv.
clean:
	rm -rf ros_ws/build ros_ws/install ros_ws/log

distclean: clean
	rm -rf $(VENV)
