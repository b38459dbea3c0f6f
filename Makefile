# The two set-up-free commands of the README: `make reproduce` and `make test`.
# Both create (or reuse) the project's own virtual environment in .venv.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: reproduce test venv clean

venv: $(STAMP)

# torch is pinned to the CPU build that lies on this machine's disk (an unpinned
# torch pulls a multi-GB CUDA build); it is installed before the package so that
# the package's `torch>=` range is already satisfied.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[test]"
	touch $(STAMP)

reproduce: $(STAMP)
	$(PY) recipes/pendulum_swingup.py --seeds 0-4 --max-trials 6400 --until-balanced --out runs/reproduce

# the test suite also runs the Ray Tune sweep (tests/test_sweep.py) and the sb3 peer (tests/test_peers.py):
# the optional extras `ray` and `peers`
$(VENV)/.installed-ray: $(STAMP)
	$(PY) -m pip install -q -e ".[test,ray,peers]"
	touch $@

test: $(VENV)/.installed-ray
	$(PY) -m pytest

clean:
	rm -rf $(VENV) runs
