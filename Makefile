# rlsweep: the two commands of the README's quick start, and the rest.
PY ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: all install report-full test test-slow lint bench peers clean

# Python caches the bytecode of what it imports, even where the environment says not to
# (PYTHONDONTWRITEBYTECODE): every rlsweep process imports about 2,000 modules (JAX, SciPy,
# gymnax, Optuna, ...), and compiling them from source again costs each process 6-9 s
# (benchmarks/imports.py; docs/benchmarks.md, "The test suite"). uv installs without
# compiling them; the first process writes them, into the virtual environment and the
# source tree's __pycache__.
unexport PYTHONDONTWRITEBYTECODE

# Install into a virtual environment and run the main job: the seed report's grid on a
# quick budget, written to reports/quick/index.html (`make report-full` for the real budget).
all: install
	$(BIN)/rlsweep report --quick

report-full: install
	$(BIN)/rlsweep report

# uv resolves and installs the same packages as pip, in parallel (docs/benchmarks.md,
# "Quick start and the full report"); pip does it where uv is not to be had.
$(BIN)/python:
	$(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/python -m pip install --quiet uv || $(BIN)/python -m pip install --quiet --upgrade pip

install: $(BIN)/python
	$(BIN)/python -m uv pip install --quiet --python $(BIN)/python -e '.[test]' \
	  || $(BIN)/python -m pip install --quiet -e '.[test]'

# Install and run the default test suite (the one CI runs).
test: install
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup -p no:cacheprovider

test-slow: install
	$(BIN)/python -m pytest -q -m slow -p no:cacheprovider

lint: install
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

bench: install
	$(BIN)/python benchmarks/throughput.py

# rlsweep beside PyTorch, Stable-Baselines3 and rejax (their own environment; ~30 min).
PEERS := benchmarks/peers/.venv
$(PEERS)/bin/python:
	$(PY) -m venv $(PEERS) || python3 -m venv $(PEERS)
	$(PEERS)/bin/python -m pip install --quiet torch==2.13.0
	$(PEERS)/bin/python -m pip install --quiet -e . -r benchmarks/peers/requirements.txt

peers: $(PEERS)/bin/python
	$(PEERS)/bin/python benchmarks/peers/run.py --json benchmarks/peers/last-run.json

clean:
	rm -rf $(VENV) runs reports build dist src/*.egg-info .pytest_cache
