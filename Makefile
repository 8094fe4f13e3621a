# lfmloc: two commands on a fresh machine.
#   make demo   simulate a sample with the paper's optics and write raw/white/truth
#   make test   run the test suite
#   make experiments   regenerate docs/results.md (the paper's experiments, peers, CRLB)
#   make docs   build the documentation site into docs/_build/html (warnings are errors)
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
# one stamp per set of extras: `make demo` installs only lfmloc and what it runs
CORE   := $(VENV)/.installed-core
DEV    := $(VENV)/.installed-dev
DOCS   := $(VENV)/.installed-docs
DEMO_OUT ?= demo_output

.PHONY: install demo test test-all lint bench experiments experiments-quick docs clean

$(CORE): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	touch $(CORE)

$(DEV): $(CORE)
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(DEV)

$(DOCS): $(DEV)
	$(BIN)/python -m pip install --quiet -e ".[dev,docs]"
	touch $(DOCS)

install: $(CORE)

demo: $(CORE)
	$(BIN)/lfmloc demo --out $(DEMO_OUT) --force

test: $(DEV)
	$(BIN)/ruff check src tests benchmarks experiments examples
	$(BIN)/ruff format --check src tests benchmarks experiments examples
	$(BIN)/python -m pytest -q

test-all: $(DEV)
	$(BIN)/python -m pytest -q -m "slow or not slow"

lint: $(DEV)
	$(BIN)/ruff check src tests benchmarks experiments examples
	$(BIN)/ruff format --check src tests benchmarks experiments examples

# the paper's experiments, the peers and the Cramer-Rao bound: docs/results.md, docs/img/
experiments: $(DEV)
	MPLBACKEND=Agg $(BIN)/python experiments/run_all.py

# a reduced run (under 5 minutes) into experiments/out-quick/; CI runs it
experiments-quick: $(DEV)
	MPLBACKEND=Agg $(BIN)/python experiments/run_all.py --quick

# the documentation site: the pages, the API, the command line and the gallery (run on
# simulated data, seconds per example); any warning fails the build
docs: $(DOCS)
	MPLBACKEND=Agg $(BIN)/sphinx-build -W --keep-going -q -b html docs docs/_build/html
	@echo "docs/_build/html/index.html"

bench: $(DEV)
	$(BIN)/python benchmarks/bench_psf.py

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache .ruff_cache docs/_build docs/auto_examples
