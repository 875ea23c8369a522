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
	$(VENV)/bin/morphoalign align sample_meshes --out $(DEMO_OUT) --points 100
	@echo "Open $(DEMO_OUT)/report/index.html in a browser."

test: $(STAMP) gl
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) reports/demo .pytest_cache
