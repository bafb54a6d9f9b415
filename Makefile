# One-command workspace. `make demo` and `make test` set everything up first (idempotent: stamp
# files under .venv/ skip the steps whose inputs did not change).
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMPS := $(VENV)/.stamps
PYTHON_PACKAGES := medor_core medor_sim_bridge medor_perception medor_dynamics medor_planner
MSG_SOURCES := $(wildcard src/medor_msgs/msg/*.msg src/medor_msgs/srv/*.srv) src/medor_msgs/CMakeLists.txt src/medor_msgs/package.xml
PKG_METADATA := $(foreach p,$(PYTHON_PACKAGES),src/$(p)/setup.py src/$(p)/setup.cfg src/$(p)/package.xml)
# Tests and nodes share a 2-core machine: one torch/BLAS thread each (see README).
export OMP_NUM_THREADS ?= 1

.PHONY: setup demo test lock clean
setup: $(STAMPS)/packages

$(STAMPS)/venv: tools/check_prereqs.sh
	bash tools/check_prereqs.sh $(PYTHON)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	mkdir -p $(STAMPS) && touch $@

$(STAMPS)/requirements: requirements.lock $(STAMPS)/venv
	$(PY) -m pip install --disable-pip-version-check -q -r requirements.lock
	touch $@

$(STAMPS)/interfaces: $(MSG_SOURCES) tools/build_interfaces.py $(STAMPS)/requirements
	$(PY) tools/build_interfaces.py
	touch $@

$(STAMPS)/packages: $(PKG_METADATA) $(STAMPS)/interfaces
	$(PY) -m pip install --disable-pip-version-check -q --no-deps --no-build-isolation $(foreach p,$(PYTHON_PACKAGES),-e src/$(p))
	$(PY) -c "import rclpy, medor_msgs.msg, medor_core.codecs, torch, open3d, pybullet, mujoco"
	touch $@

demo: setup
	$(PY) tools/sim_demo.py

test: setup
	$(PY) -m pytest

lock:
	$(PYTHON) tools/lock_requirements.py

clean:
	rm -rf build $(VENV)
