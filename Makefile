# mixcvar_ros quickstart: `make run` trains the default experiment, `make test` runs the suite.
# Both create .venv (Python 3.11) on first use and install the pinned set from constraints.txt.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.mixcvar-installed
# What `pip install .` copies into $(VENV)/share: reinstall when any of it changes.
INSTALL_INPUTS := constraints.txt setup.py setup.cfg package.xml resource/mixcvar_ros \
	mixcvar_ros/executables.py mixcvar_ros/gymnasium_plugin.py $(wildcard config/*.yaml)

# DDS must stay on loopback on these machines; each make invocation gets its own domain.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= $(shell echo $$(( $$$$ % 100 + 1 )))
# pip puts the ament index (share/) under the venv; this lets get_package_share_directory find it.
export AMENT_PREFIX_PATH := $(abspath $(VENV))$(if $(AMENT_PREFIX_PATH),:$(AMENT_PREFIX_PATH))
export PYTHONDONTWRITEBYTECODE := 1

ARGS ?=
# The slowest tests are listed at the end, to keep the suite near its ~15-minute budget.
PYTEST_ARGS ?= --durations=25

.PHONY: run test install clean

install: $(STAMP)

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(PY) $(INSTALL_INPUTS)
	$(PY) -m pip install --quiet --upgrade pip setuptools wheel
	# torch first, pinned: anything unpinned that needs torch would otherwise pull a CUDA build.
	$(PY) -m pip install --quiet -c constraints.txt "$$(grep -E '^torch==' constraints.txt)"
	$(PY) -m pip install --quiet -c constraints.txt ".[ros-wheels,test,cluster]"
	touch $(STAMP)

run: $(STAMP)
	$(PY) -m mixcvar_ros learner $(ARGS)

test: $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS)

clean:
	rm -rf build install log *.egg-info
