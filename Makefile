# The two set-up commands: `make demo` (the whole cell in simulation) and `make test`.
# Each creates .venv and installs flexcell with its dev extra on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
export MUJOCO_GL ?= egl
export OMP_NUM_THREADS ?= 1
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: demo test test-all bench lint schema clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/flexcell demo

test: $(STAMP)
	$(PY) -m pytest -m "not slow" -q

test-all: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	for a in bus learning planning vision sim; do $(VENV)/bin/flexcell bench $$a; done

lint: $(STAMP)
	$(VENV)/bin/ruff check shared drivers services tests

schema: $(STAMP)
	$(VENV)/bin/flexcell schema --out schema

clean:
	rm -rf $(VENV) var build *.egg-info
