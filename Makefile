# vio_ros: `make demo` and `make test` work on a fresh clone (they create .venv themselves).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.vio_ros_installed
TF_STAMP := $(VENV)/.tf2_msgs_built
SOURCES := $(shell find vio_ros -name '*.py') setup.py setup.cfg package.xml $(wildcard config/*.yaml) $(wildcard lib/vio_ros/*)
export AMENT_PREFIX_PATH := $(abspath $(VENV))
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
# a per-run DDS domain so parallel runs on one machine do not hear each other
export ROS_DOMAIN_ID ?= $(shell python3 -c "import random; print(random.randint(1, 100))")
export ROS_LOG_DIR := $(abspath build/ros_log)
export MPLBACKEND := Agg
VIO_DATA_DIR ?= ../shared/data
export VIO_DATA_DIR

.PHONY: install demo test lint bench soak sweeps renders worlds clean

$(VENV)/.deps: requirements/ros.txt requirements/base.txt requirements/dev.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements/ros.txt -r requirements/base.txt -r requirements/dev.txt
	touch $@

# tf2_msgs/TFMessage for /tf: not on PyPI, generated from its .msg into the venv (interfaces/)
$(TF_STAMP): $(VENV)/.deps requirements/tf.txt interfaces/build.sh $(wildcard interfaces/tf2_msgs/*) interfaces/tf2_msgs/msg/TFMessage.msg
	$(PY) -m pip install -q -r requirements/tf.txt
	interfaces/build.sh $(VENV) build/interfaces
	touch $@

$(STAMP): $(VENV)/.deps $(TF_STAMP) $(SOURCES)
	$(PY) -m pip install -q --no-deps --no-build-isolation .
	touch $@

install: $(STAMP)

# the main job on data the project generates itself: render a drive, run the VO + filter offline,
# then the ROS path (Málaga-layout extract -> malaga_to_bag -> vio_replay -> vio_node)
demo: $(STAMP)
	$(VENV)/bin/vio_simulate --duration 40 --out build/demo/sim
	$(VENV)/bin/vio_run --dataset build/demo/sim --out build/demo/run
	$(VENV)/bin/vio_bag_demo --duration 40 --out build/demo/ros

lint: $(STAMP)
	$(VENV)/bin/ruff check vio_ros test bench
	$(VENV)/bin/mypy

test: lint
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m bench.run_bench --out build/bench.json

# hours of running: 30 min of a rendered shuttle drive (IMU 200 Hz, 640x480 at 20 Hz) replayed at
# 2x by vio_replay in its own process into vio_node; RSS, drops, latency (~20 min, ~11 GB of bag
# in build/soak while it runs) -> build/soak/soak.json and build/bench.json ("soak")
soak: $(STAMP)
	$(PY) -m bench.soak_bench --rate 2 --out build/soak --bench-json build/bench.json

# the full 42-case sweeps of the foundation issue (real data in $(VIO_DATA_DIR))
sweeps: $(STAMP)
	$(PY) -m bench.run_sweeps --out build/sweeps

# the VO issue's acceptance runs: KITTI 00 and EuRoC V1_01 rendered, then vio_run, then the
# worlds matrix, each case from four starts (~20 min)
renders: $(STAMP)
	$(PY) -m bench.run_renders --out build/renders

# the worlds matrix alone (8 rendered streets, 4 starts each, ~12 min)
worlds: $(STAMP)
	$(PY) -m bench.run_worlds --out build/renders/worlds

clean:
	rm -rf build $(VENV) *.egg-info
