# The two commands a newcomer needs: `make demo` and `make test`.
# Everything runs in .venv, created on first use from PyPI. `make test` also runs the
# node's tests against a real ROS 2 when there is one: ../shared/ros here and in CI,
# or a sourced Jazzy (/opt/ros/jazzy/setup.bash) on a robot's machine.
SHELL   := /bin/bash
PYTHON  ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
ROS_DIR ?= ../shared/ros
DEMO_STAMP := $(VENV)/.demo-stamp
TEST_STAMP := $(VENV)/.test-stamp
ROS_STAMP  := $(VENV)/.ros-stamp
PIP := $(BIN)/python -m pip install --quiet --disable-pip-version-check
# the shared ROS 2 is used when it is there (CI fails if its tests then skip)
ROS_PREREQ := $(if $(wildcard $(ROS_DIR)/activate.sh),$(ROS_STAMP),)
WITH_ROS := if [ -f "$(ROS_DIR)/activate.sh" ]; then . "$(ROS_DIR)/activate.sh" && \
	export FALM_REQUIRE_ROS=1; fi; export PATH="$(abspath $(BIN)):$$PATH";
PYTEST := $(BIN)/python -m pytest -p no:launch_testing -p no:launch_ros

.PHONY: demo test bench lint clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# the demo needs the runtime dependencies only
$(DEMO_STAMP): setup.py setup.cfg package.xml | $(BIN)/python
	$(PIP) -e .
	@touch $@

# the tests: the test extra (pytest, hypothesis, ruff, pyulog, colcon for the package)
$(TEST_STAMP): setup.py setup.cfg package.xml | $(BIN)/python
	$(PIP) -e ".[test]"
	@touch $@ $(DEMO_STAMP)

# what the ROS 2 Python code needs at run time (rclpy, launch, ros2cli)
$(ROS_STAMP): $(wildcard $(ROS_DIR)/requirements.txt) | $(BIN)/python
	$(PIP) -r $(ROS_DIR)/requirements.txt
	@touch $@

demo: $(DEMO_STAMP)
	$(BIN)/falm demo

test: $(TEST_STAMP) $(ROS_PREREQ)
	@$(WITH_ROS) $(PYTEST) -q -rs test

bench: $(TEST_STAMP) $(ROS_PREREQ)
	@$(WITH_ROS) $(BIN)/python bench/run.py

lint: $(TEST_STAMP)
	$(BIN)/ruff check falm_monitor test bench launch setup.py

clean:
	rm -rf $(VENV) build install log falm-demo *.egg-info
