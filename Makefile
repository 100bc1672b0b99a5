# slcapture — quick start: `make demo`, `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint format clean fixtures bench serve

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m slcapture.demo

# the REST service and workbench page on http://127.0.0.1:8000: a simulated station (box on a
# floor) and a simulated workbench (checkerboard poses); SERVE_ARGS replaces them
SERVE_ARGS ?= --device 'sim://astra?scene=box_on_floor' \
              --device 'sim://astra?scene=calibration_sequence'
serve: $(STAMP)
	$(BIN)/python -m slcapture serve $(SERVE_ARGS)

fixtures: $(STAMP)
	$(BIN)/python fixtures/regenerate.py

# on every core (pytest-xdist), one thread per worker (OpenCV's and the BLAS's threads
# only compete with the other workers: 18 % more CPU time); the tests on PostgreSQL and
# Redis together on one worker
test: $(STAMP)
	$(BIN)/ruff check .
	OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 \
	  $(BIN)/python -m pytest -q -n auto --dist loadgroup

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
