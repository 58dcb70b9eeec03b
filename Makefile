# PBF layer-to-layer spatial control: the commands users run.
#   make demo    the closed loop on the simulated plant (prism, 30 layers, control from 10)
#   make test    setup when needed, then every test (unit, node, lint); prints its time
#   make test-fast  the unit tests alone (no ROS process, no multi-layer run)
#   make setup   ros2_ws/.venv + colcon build of src/ into ros2_ws/install
#   make bench   the benchmarks (JSON lines with their in-command baselines)
#   make lint    flake8 (ament configuration), pep257, package.xml checks
SHELL := /bin/bash
WS := ros2_ws
VENV_STAMP := $(WS)/.venv/.pbf_stamp
BUILD_STAMP := $(WS)/install/.pbf_stamp
SRC_FILES := $(shell find src -type f -not -path '*/__pycache__/*' -not -name '*.pyc' \
               -not -path '*/.pytest_cache/*' -not -path '*/.hypothesis/*')
IN_WS := source $(WS)/env.sh &&
PYTEST_ARGS ?=
# make test runs the suite on this many pytest-xdist workers (one per core of a 2-core host);
# a module's tests stay on one worker, so its module fixtures (a demo run) run once.
TEST_WORKERS ?= 2

.PHONY: setup demo test test-fast bench lint clean

setup: $(BUILD_STAMP)

$(VENV_STAMP): $(WS)/requirements.txt $(WS)/requirements-ros.txt $(WS)/setup.sh \
               $(WS)/fixup_wheel_cmake.py
	bash $(WS)/setup.sh

$(BUILD_STAMP): $(VENV_STAMP) $(SRC_FILES)
	bash $(WS)/build.sh

demo: setup
	$(IN_WS) pbf demo

test:
	@start=$$(date +%s); status=0; \
	$(MAKE) --no-print-directory setup || exit $$?; \
	tests=$$(date +%s); \
	$(IN_WS) python -m pytest -n $(TEST_WORKERS) --dist loadscope tests src/*/test \
	  $(PYTEST_ARGS) || status=$$?; \
	end=$$(date +%s); echo "make test: tests $$(( end - tests )) s, set-up and tests \
	$$(( end - start )) s"; exit $$status

test-fast: setup
	$(IN_WS) python -m pytest -n $(TEST_WORKERS) --dist loadscope src/*/test -m 'not ros and not slow and not linter' \
	  $(PYTEST_ARGS)

bench: setup
	$(IN_WS) python bench/run.py

lint: setup
	$(IN_WS) python -m pytest src/*/test tests -m linter $(PYTEST_ARGS)

clean:
	rm -rf $(WS)/build $(WS)/install $(WS)/log
