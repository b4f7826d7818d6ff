# One virtual environment, pinned by constraints.txt; every target sets it up first.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.filterkit-installed

.PHONY: setup demo test test-slow bench docs clean

$(STAMP): constraints.txt setup.cfg pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet -c constraints.txt -e '.[test,bench,softrobot,broad,docs]'
	touch $(STAMP)

setup: $(STAMP)

# The main job: a controlled comparison on the built-in pendulum task (table + results/demo.png).
demo: setup
	$(PY) -m filterkit demo

# The default suite (unit tests, filter math, notebooks, docs examples); long checks are marked slow.
test: setup
	$(PY) -m pytest -q
	$(PY) -m pytest -q --nbmake notebooks/

test-slow: setup
	$(PY) -m pytest -q -m slow

bench: setup
	$(PY) benchmarks/classical_speed.py

# The documentation site (mkdocs, warnings and broken links are errors) into site/. The tutorials
# are executed here, so the site shows their outputs and figures (a failing cell fails the build).
docs: setup
	FILTERKIT_DOCS_EXECUTE=true $(PY) -m mkdocs build --strict

clean:
	rm -rf $(VENV) results .pytest_cache site
