# Two commands for a new user: `make demo` and `make test`.
VENV ?= .venv
PYTHON ?= python3
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
DEMO_OUT ?= reports/demo

.PHONY: demo test gl install clean bench

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	@touch $(STAMP)

install: $(STAMP)

gl:
	@bash scripts/ensure-offscreen-gl.sh

demo: $(STAMP) gl
	@echo "The alignment pipeline is not wired into the demo yet: running the sampling step."
	@mkdir -p $(DEMO_OUT)
	$(VENV)/bin/morphoalign sample sample_meshes --points 200 --out $(DEMO_OUT)/clouds.npz --csv $(DEMO_OUT)/clouds.csv

test: $(STAMP) gl
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) reports/demo .pytest_cache
