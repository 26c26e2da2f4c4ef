# rlsweep: the two commands of the README's quick start, and the rest.
PY ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: all install report test test-slow lint bench clean

# Install into a virtual environment and run the main job.
all: install
	$(BIN)/rlsweep train --algo dqn --aggregation max --episodes 150 --seeds 5 \
	    --hidden-dim 64 --lr 0.001 --epsilon-decay 0.99 --out runs/quickstart-dqn-max
	$(BIN)/rlsweep train --algo reinforce --baseline td0 --episodes 300 --seeds 5 \
	    --hidden-dim 128 --lr-policy 0.00228 --lr-value 0.002119 --out runs/quickstart-reinforce-td0
	$(BIN)/rlsweep plot runs/quickstart-dqn-max runs/quickstart-reinforce-td0 --out runs/quickstart.png

$(BIN)/python:
	$(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

install: $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'

# Install and run the default test suite (the one CI runs).
test: install
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/python -m pytest -q -n 2 -p no:cacheprovider

test-slow: install
	$(BIN)/python -m pytest -q -m slow -p no:cacheprovider

lint: install
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

bench: install
	$(BIN)/python benchmarks/throughput.py

clean:
	rm -rf $(VENV) runs build dist src/*.egg-info .pytest_cache
