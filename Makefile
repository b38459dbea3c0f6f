# The two set-up-free commands of the README: `make reproduce` and `make test`.
# Both create (or reuse) the project's own virtual environment in .venv, with the
# newest torchrl and tensordict that pyproject.toml admits (what a fresh
# `pip install -e .` picks). `make test-oldest` runs the suite's fast part
# against the oldest supported pair, in .venv-oldest.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
OLDEST := .venv-oldest
OLDEST_PY := $(OLDEST)/bin/python
OLDEST_STAMP := $(OLDEST)/.installed
# the oldest torchrl / tensordict pyproject.toml admits (>=0.14)
OLDEST_PINS := torchrl==0.14.1 tensordict==0.14.3
# test processes (pytest-xdist), one per core of the 2-core machines this is run on; TEST_JOBS=0: one process
TEST_JOBS ?= 2

.PHONY: reproduce test test-oldest venv clean

venv: $(STAMP)

# torch is pinned to the CPU build that lies on this machine's disk (an unpinned
# torch pulls a multi-GB CUDA build); it is installed before the package so that
# the package's `torch>=` range is already satisfied. `-U torchrl tensordict`:
# the newest pair within the pins, also in a .venv made before they were widened.
$(STAMP): pyproject.toml ctrnn_torchrl/_version.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[test]" -U torchrl tensordict
	touch $(STAMP)

reproduce: $(STAMP)
	$(PY) recipes/pendulum_swingup.py --seeds 0-4 --max-trials 6400 --until-balanced --out runs/reproduce

# the test suite also runs the Ray Tune sweep (tests/test_sweep.py), the sb3 peer (tests/test_peers.py) and the
# POMDP suite's pieces (tests/test_suite.py) and builds the documentation (tests/test_docs.py): the optional
# extras `ray`, `peers`, `suite` and `docs`
$(VENV)/.installed-ray: $(STAMP) pyproject.toml
	$(PY) -m pip install -q -e ".[test,ray,peers,suite,docs]"
	touch $@

# CTRNN_TORCHRL_REQUIRE_NATIVE=1: a failed build of the native kernels fails the suite (tests/conftest.py)
test: $(VENV)/.installed-ray
	CTRNN_TORCHRL_REQUIRE_NATIVE=1 $(PY) -m pytest -n $(TEST_JOBS)

$(OLDEST_STAMP): pyproject.toml ctrnn_torchrl/_version.py
	test -x $(OLDEST_PY) || $(PYTHON) -m venv $(OLDEST)
	$(OLDEST_PY) -m pip install -q --upgrade pip
	$(OLDEST_PY) -m pip install -q torch==2.13.0
	$(OLDEST_PY) -m pip install -q -e ".[test]" $(OLDEST_PINS)
	touch $(OLDEST_STAMP)

# the suite without its slow tests (tests/conftest.py names them), on the oldest pair
test-oldest: $(OLDEST_STAMP)
	$(OLDEST_PY) -c "import torch, torchrl, tensordict; print('torch', torch.__version__, 'torchrl', torchrl.__version__, 'tensordict', tensordict.__version__)"
	CTRNN_TORCHRL_REQUIRE_NATIVE=1 $(OLDEST_PY) -m pytest -n $(TEST_JOBS) -m "not slow"

clean:
	rm -rf $(VENV) $(OLDEST) runs site
