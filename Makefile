# ctflow: `make demo` runs the default workflow end to end; `make test` runs the tests.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
CTFLOW  = $(VENV)/bin/ctflow
# Debian packages that some tests use (pymeshlab's OpenGL runtime); more join as stages need them
DEB_PACKAGES ?= libgl1 libopengl0 libglib2.0-0 calculix-ccx chromium chromium-driver

.PHONY: install system-packages demo test bench lint clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev,bench]"
	touch $@

install: $(VENV)/.installed system-packages

system-packages:
	@bash .ci/system-packages.sh $(DEB_PACKAGES)

demo: install
	$(CTFLOW) run workflows/hand.toml

test: install
	$(PY) -m pytest -q

bench: install
	@for b in benchmarks/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

.PHONY: docs
# the docs site into build/site/, warnings as errors; the stage reference is generated from the code (docs/hooks.py)
docs: install
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

lint: install
	$(VENV)/bin/ruff check ctflow tasks tests benchmarks

clean:
	rm -rf $(VENV) .ctflow workflows/.ctflow .pytest_cache
