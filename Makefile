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
STUDY  ?= main
ARGS   ?=

.PHONY: install test train sweep bench reproduce clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest tests

train: $(STAMP)
	$(VENV)/bin/hepn-train --task $(TASK) --method $(METHOD) --num-agents $(N) --seeds $(SEEDS) $(if $(STEPS),--total-steps $(STEPS)) $(ARGS)

sweep: $(STAMP)
	$(VENV)/bin/hepn-train sweep --task $(TASK) --method $(METHOD) --num-agents $(N) --seeds $(SEEDS) --coefs $(COEFS) $(if $(STEPS),--total-steps $(STEPS)) $(ARGS)

bench: $(STAMP)
	$(PY) experiments/bench_envs.py
	$(PY) experiments/bench_nets.py
	$(PY) experiments/bench_train.py

reproduce: $(STAMP)
	$(PY) experiments/reproduce.py $(STUDY) $(ARGS)

clean:
	rm -rf $(VENV) runs
