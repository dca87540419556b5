# hepn-jax: every target creates the virtual environment if it is missing.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

TASK   ?= rendezvous
METHOD ?= hepn
N      ?= 10
STEPS  ?=
SEEDS  ?= 1
COEFS  ?= 0 0.01 0.05 0.1 0.5 1
SWEEP  ?=
TEACHER ?=
STUDY  ?= main
ARGS   ?=
# pytest-xdist worker processes for `make test` (0: one process); whole files go to one worker,
# so the compiled functions a file shares are compiled once.
TEST_WORKERS ?= 2

.PHONY: install test train sweep bench reproduce device-wheels clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(VENV)/bin/ruff check src tests experiments
	$(PY) -m pytest tests -n $(TEST_WORKERS) --dist loadfile

train: $(STAMP)
	$(VENV)/bin/hepn-train --task $(TASK) --method $(METHOD) --num-agents $(N) --seeds $(SEEDS) $(if $(STEPS),--total-steps $(STEPS)) $(if $(TEACHER),--teacher $(TEACHER)) $(ARGS)

sweep: $(STAMP)
	$(VENV)/bin/hepn-train sweep --task $(TASK) --method $(METHOD) --num-agents $(N) --seeds $(SEEDS) $(if $(SWEEP),--sweep $(SWEEP),--coefs $(COEFS)) $(if $(STEPS),--total-steps $(STEPS)) $(ARGS)

bench: $(STAMP)
	$(PY) experiments/bench_envs.py
	$(PY) experiments/bench_nets.py
	$(PY) experiments/bench_train.py

reproduce: $(STAMP)
	$(PY) experiments/reproduce.py $(STUDY) $(ARGS)

# Wheels for a GPU machine's Python 3.12 image without network access (it lacks brax and brax's
# import-time needs);
# see experiments/device_runs.py. The versions are the ones tested here.
DEVICE_WHEELS := brax==0.14.2 mujoco==4.0.1 mujoco-core==4.0.1 mujoco-mjx==3.17.0 glfw==2.11.1 jaxopt==0.8.5 trimesh==5.2.5
device-wheels: $(STAMP)
	$(PY) -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 \
	  --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
	  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .whl $(DEVICE_WHEELS)

clean:
	rm -rf $(VENV) runs
