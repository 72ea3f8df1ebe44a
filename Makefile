# One entry point for people and CI.  `make setup` creates .venv and installs the package
# with the ROS 2 wheels, numba and the test tools; every other target runs it first.
VENV   ?= .venv
PY     := $(VENV)/bin/python
CPI2   := $(VENV)/bin/cpi2
OUT    ?= results

.PHONY: setup demo test test-core test-fast test-loaded reproduce studies bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: setup.py setup.cfg package.xml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,ros,fast]'
	touch $(VENV)/COLCON_IGNORE $@

# The main job: C-PI² learns the via-points task through the ROS 2 graph
# (simulator, impedance controller and learner as separate processes).
demo: setup
	rm -rf runs/demo
	$(CPI2) run --task via-points --algorithm cpi2 --rollouts 200 --seed 0 --out runs/demo
	$(CPI2) inspect runs/demo/bags/epoch_0038.mcap | tail -n 2

# Every test (what CI runs).
test: setup
	$(PY) -m pytest -q test

# The tests that start no DDS participant (pytest marker `graph`, see test/conftest.py).
test-core: setup
	$(PY) -m pytest -q -m "not graph" test

# The unit tests: no DDS participant, no other process, nothing over about half a second.
test-fast: setup
	$(PY) -m pytest -q -m "not graph and not slow" test

# The whole suite while one CPU hog per core keeps the machine busy (not what CI runs).
test-loaded: setup
	PY=$(PY) scripts/test_loaded.sh

# The paper's Figs. 1-3 in-process: 10 seeds x 2005 rollouts per algorithm.
reproduce: setup
	$(CPI2) reproduce --task via-points --out $(OUT)/via-points
	$(CPI2) reproduce --task via-gains --out $(OUT)/via-gains
	$(CPI2) reproduce --task via-points-boolean --out $(OUT)/via-points-boolean
	$(CPI2) reproduce --task coupling --out $(OUT)/coupling

# The evidence of docs/science.md and docs/dimensions.md: every shipped study, one after the other (about 2 minutes).
studies: setup
	for f in studies/*.yaml; do $(CPI2) study $$f --out $(OUT)/studies/$$(basename $$f .yaml) --quiet || exit 1; done

bench: setup
	$(CPI2) bench

clean:
	rm -rf $(VENV) build install log *.egg-info
