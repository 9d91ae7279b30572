# make run: set up and run the main job into runs/default/.  make test: set up and run the tests.
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
PYTHON ?= python3

.PHONY: setup run test bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/install-system-deps.sh
	bash scripts/install-system-deps.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

run: setup
	$(VENV)/bin/rbus run --out runs/default

# BLAS single-threaded as in every rbus command (pipeline/cli.py): two workers on two cores, no spinning
test: setup
	OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 $(PY) -m pytest -q -n 2 tests

bench: setup
	for name in $$($(VENV)/bin/rbus bench --list); do $(VENV)/bin/rbus bench $$name; done

clean:
	rm -rf $(VENV) runs .pytest_cache
