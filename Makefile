# Two commands do all the set-up on a fresh machine (see README):
#   make demo   MDRC end to end: collect 3 source cities, meta-train, few-shot, defend hangzhou_1 (unseen network)
#   make test   the test suite
# Both create .venv on first use. torch==2.13.0 is installed first and on its own, from pip's
# configured index: where that index has a CPU wheel (this machine's local one does) it is the
# CPU build; from PyPI it is the default CUDA build on Linux. For the CPU-only build, first run
#   python3 -m venv .venv && .venv/bin/pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
# and the install below keeps that torch.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.mdrc-installed

.PHONY: demo test lint install

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[test,ray,export,serve]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/mdrc demo

test: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check mdrc_rl tests benchmarks scripts
